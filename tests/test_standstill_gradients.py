"""Regression: the non-finite gradients of the fuzz campaign at low speed and friction (issue 12).

`experiments/fuzz_envelope.py` found a few cases (15 of 89 792 with seed 0; 11 of them with
v0 = 0, 13 with some wheel on low friction, μ 0.2–0.4) whose states and KPIs are finite but
whose reverse-mode gradients are NaN. They were first blamed on the differentiable allocator's
reverse pass. Found instead, on one such case, with the plant guard of that time (from
`envelope.sample(default_rng(5), ...)`: step_steer, v0 = 0, steer −110.38°, μ 0.6476, mass
×1.0642, mu_left 0.2453, floored to μ 0.2; of its 64 neighbours at ±1e-4° steer 48 fail):

- the allocator's VJP is finite on every recorded closed-loop problem of these runs (all 133
  steps, random cotangents); a custom-VJP probe around each stage of the period shows the first
  non-finite cotangent in the PLANT step, after the incoming cotangent has grown to ~4e34;
- the growth is the discrete plant map itself: near the end the car coasts at 0.12 m/s with
  zero torque (pedal < 0 below the regen speed) and the front-left wheel (μ 0.2, wheel angle
  beyond 25°) chatters in ω 0.75–0.94 rad/s; there ∂ω⁺_FL/∂ω_FL of one 15 ms step is ≈ +37 or
  −41 (central differences of the forward map agree with AD), so the adjoint grows ×15–50 per
  step and overflows float32 after ~25 steps; inf·0 then gives NaN;
- the forward map is genuinely sensitive there: ±1e-5 relative changes of the mass switch the
  run between two end states (the wheel spinning up to 6 rad/s, or the chatter), so the loss
  is not a smooth function of the parameters at these points;
- holding W constant under differentiation (`Ros2(frozen_jacobian=True)`) leaves the same 48 of
  64 non-finite: it is not the second-order terms of the implicit integrator.

(Diagnosed on that standstill case.) The cause was the integrator's guard, not the physics:
the wheel crossed its force peak within a 2.5 ms substep, and the guard then ZEROED its
positive own-spin diagonal in W, i.e. stepped it explicitly, so it overshot back and forth
across the peak. The converged map (n_substeps 12, 60, 240) contracts there: ∂ω⁺/∂ω ≈ 0.014,
ω_FL after the step 0.4995 rad/s, where the old 6-substep map gave 0.884. The guard now
mirrors the diagonal (−|d|, `dynamics.linearise`), and the 6-substep map matches the
converged one. Re-running the campaign's 18 failing cases (and 54 neighbours): 2 of 18 (3 of
72) still non-finite, in closed loops whose torque chatters every period on μ ≈ 0.2–0.5. The
full campaign again (seed 0, 1e5 cases): 5 non-finite gradients, none at standstill (README).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import dynamics as dyn

# The plant state, parameters and command of one chattering step of the case above (dumped
# from the closed loop at float32; mass 296·1.06423 kg, μ_road = 0.6476·(0.2/0.6476, 1, ...)).
MASS = 315.01153564453125
MU_ROAD = (0.20000000298023224, 0.6475703120231628, 0.20000000298023224, 0.6475703120231628)
STATE = {
    "vx": 0.12394756078720093,
    "vy": -0.02958892099559307,
    "r": -0.03770744428038597,
    "omega": (0.80484539270401, 0.7171409130096436, 0.45093685388565063, 0.6611225605010986),
    "ax": 0.09790609776973724,
    "ay": -0.10655292123556137,
}
STEER_WHEEL = -1.9264886379241943  # rad
PERIOD = 0.015  # s


def _plant_step(n_substeps: int = 6):
    """(f, y0): one 15 ms plant step from the dumped state as a function of the 7 velocity
    states y = (vx, vy, r, ω_1..4), jitted, with `n_substeps` substeps."""
    f32 = jnp.float32
    pp = dyn.PlantParams.per22(n_substeps=n_substeps)
    pp = eqx.tree_at(lambda p: (p.mass, p.mu_road), pp,
                     (jnp.asarray(MASS, f32), jnp.asarray(MU_ROAD, f32)))
    st = dyn.PlantState.initial(0.0, params=pp)
    st = eqx.tree_at(lambda s: (s.ax, s.ay), st,
                     (jnp.asarray(STATE["ax"], f32), jnp.asarray(STATE["ay"], f32)))
    inp = dyn.PlantInput(steer=jnp.asarray(STEER_WHEEL, f32), torque=jnp.zeros(4, f32),
                         brake=jnp.asarray(0.0, f32))

    def f(y):
        s = eqx.tree_at(lambda s: (s.vx, s.vy, s.r, s.omega), st, (y[0], y[1], y[2], y[3:]))
        new, _ = dyn.step(pp, s, inp, PERIOD)
        return jnp.concatenate([jnp.stack([new.vx, new.vy, new.r]), new.omega])

    y0 = jnp.asarray([STATE["vx"], STATE["vy"], STATE["r"], *STATE["omega"]], f32)
    return jax.jit(f), y0


@pytest.fixture(scope="module")
def step_map():
    return _plant_step()


def test_reverse_pass_of_the_chattering_step_is_exact(step_map):
    """The plant step's reverse-mode Jacobian at the (formerly) chattering state is finite and
    equals the central difference of the forward map, h = 1e-3 rad/s. Why that h: ω_FL⁺ ≈ 0.5
    rad/s, whose float32 spacing is 6e-8, so one unit in the last place of either evaluation
    moves the quotient by 6e-8/(2h) = 1.6 % of ∂ω⁺/∂ω ≈ 0.0091 at h = 1e-4 (more than the 1 %
    tolerance: the check then passed or failed with the machine code, e.g. XLA's LLVM
    optimisation level 3 vs 0 or 2 gave quotients one such unit apart) and 0.16 % at 1e-3;
    the map's curvature moves the quotient by < 0.4 % up to h = 3e-3 (4 % at 1e-2). Measured
    at levels 0 and 3: AD 0.0090999, quotient at 1e-3 0.0091046 / 0.0090897."""
    f, y0 = step_map
    jac = np.asarray(jax.jit(jax.jacrev(f))(y0))
    assert np.all(np.isfinite(jac))
    h = 1e-3
    e = jnp.zeros(7, y0.dtype).at[3].set(h)
    fd = (np.asarray(f(y0 + e)) - np.asarray(f(y0 - e))) / (2 * h)
    np.testing.assert_allclose(jac[3, 3], fd[3], rtol=1e-2)


def test_coasting_step_contracts_and_matches_the_converged_map(step_map):
    """The regression test of the fix: at the state where the old guard chattered, one 15 ms
    step of the default plant (6 substeps) CONTRACTS a perturbation of ω_FL (|∂ω⁺/∂ω| < 0.1;
    the converged map gives 0.014, the old guard +37, both measured by central differences
    of the forward map, no AD) and lands where the converged map lands: within 2e-3 in every
    velocity state [m/s, rad/s] of 240 substeps (measured 3.1e-4; the old guard was 0.38 rad/s
    off in ω_FL)."""
    f, y0 = step_map
    y1 = np.asarray(f(y0))
    assert np.all(np.isfinite(y1))
    h = 1e-4
    e = jnp.zeros(7, y0.dtype).at[3].set(h)
    fd = (np.asarray(f(y0 + e))[3] - np.asarray(f(y0 - e))[3]) / (2 * h)
    assert abs(fd) < 0.1
    f240, _ = _plant_step(240)
    np.testing.assert_allclose(y1, np.asarray(f240(y0)), atol=2e-3, rtol=0)


# --- a braked wheel released past its force peak (fuzz case 60301, issue 12) ------------------
#
# `envelope.sample(default_rng(0), 100000)[60301]`: pedal steer 110° at 2.4 m/s on μ 0.36, pedal
# −0.5. In period 42 the controller asks −25 N·m of the rear-left motor for one period (slip
# −0.32, past the force peak), then 0 N·m with 0.074 MPa of brake. With the mirrored guard alone
# (`spin_floor` = 0) the 6-substep map then held that wheel at its peak (slip −0.085 ± 0.005)
# for 0.7 s where 8, 12, 24 and 48 substeps let it roll back to −0.001 within one period; the
# derivative of that spurious state grew ×~20 per period, so the run's gradients overflowed
# float32 (NaN with either controller preset). State dumped from that closed loop (float32,
# `spin_floor` 0) after 42 periods; steer, torque and brake held at period 42's values.
STATE_60301 = {
    "vx": 2.330488443374634, "vy": 0.00916108675301075, "r": 0.006857695989310741,
    "omega": (10.47550106048584, 10.435985565185547, 7.1054534912109375, 9.98801326751709),
    "ax": -3.8015358448028564, "ay": 0.21119222044944763,
}  # fmt: skip
MASS_60301 = 299.40814208984375  # kg (296 · mass_scale)
MU_60301 = 0.3605477809906006
STEER_60301 = 0.23954825103282928  # rad, steering-wheel angle
BRAKE_60301 = 0.07350349426269531  # MPa


def _released_wheel(n_substeps: int, periods: int = 10):
    """(f, pp): `periods` held 15 ms plant steps from the dumped state as a jitted function of
    the plant parameters, returning (end velocity states (7,), rear-left slip per period)."""
    f32 = jnp.float32
    pp = dyn.PlantParams.per22(n_substeps=n_substeps)
    pp = eqx.tree_at(lambda p: (p.mass, p.mu_road), pp,
                     (jnp.asarray(MASS_60301, f32), jnp.full(4, MU_60301, f32)))
    st = dyn.PlantState.initial(0.0, params=pp)
    names = ("vx", "vy", "r", "omega", "ax", "ay")
    st = eqx.tree_at(lambda s: tuple(getattr(s, k) for k in names), st,
                     tuple(jnp.asarray(STATE_60301[k], f32) for k in names))
    inp = dyn.PlantInput(steer=jnp.asarray(STEER_60301, f32), torque=jnp.zeros(4, f32),
                         brake=jnp.asarray(BRAKE_60301, f32))

    def f(p):
        def body(s, _):
            s, out = dyn.step(p, s, inp, PERIOD)
            return s, out.slip[2]

        end, slip_rl = jax.lax.scan(body, st, None, length=periods)
        return jnp.concatenate([jnp.stack([end.vx, end.vy, end.r]), end.omega]), slip_rl

    return jax.jit(f), pp


def test_released_wheel_rolls_back_like_the_converged_map():
    """With the default `spin_floor` (W's wheel entry at least 0.1 × the secant spin stiffness,
    `dynamics.linearise`) the 6-substep map lets the wheel roll back as the converged map does:
    after 10 periods every velocity state within 2e-3 [m/s, rad/s] of 240 substeps (measured
    6.2e-4 in ω_RR, 1.4e-4 in v_x), and the rear-left slip above −0.01 from the first period on
    (measured −0.0008; 240 substeps −0.0008). The control, `spin_floor` = 0 (the mirrored
    tangent alone, the guard before), must still stick at the peak (slip below −0.05 in every
    period, measured −0.085 ± 0.003), else this test no longer exercises the cause. The
    derivative of the end state w.r.t. the mass (forward mode, cheaper to compile than the
    reverse pass) is finite."""
    f6, pp = _released_wheel(6)
    y6, slip6 = map(np.asarray, f6(pp))
    f240, pp240 = _released_wheel(240)
    y240, slip240 = map(np.asarray, f240(pp240))
    np.testing.assert_allclose(y6, y240, atol=2e-3, rtol=0)
    assert np.all(slip6 > -0.01), slip6
    assert np.all(slip240 > -0.01), slip240
    off = eqx.tree_at(lambda p: p.spin_floor, pp, jnp.asarray(0.0, jnp.float32))
    _, slip_off = map(np.asarray, f6(off))
    assert np.all(slip_off < -0.05), slip_off
    def end_state(mass):
        return f6(eqx.tree_at(lambda p: p.mass, pp, mass))[0]

    _, tangent = jax.jit(lambda m: jax.jvp(end_state, (m,), (jnp.ones_like(m),)))(pp.mass)
    assert np.all(np.isfinite(np.asarray(tangent))), tangent
