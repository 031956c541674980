"""Regression: the car coming to rest must stay finite (issue 12, the standstill case).

Cause (found by stepping the plant from the last finite state of the flagged scenario, a step
steer from standstill): the car decays towards rest exponentially, so its slips become tiny but
not 0 (1e-13 at 1e-6 m/s, 1e-20 later). In `tire.tire_forces` the λ² correction holds the ratio
ā²/(S̄² + β²); its forward-mode derivative (the plant's implicit integrator builds its Jacobian
with `jax.linearize`) contains 1/den², which underflows in float32 once den < ~1e-19 and gives
inf, then inf·0 = NaN in the 7×7 solve: every state NaN, status NUMERICAL. It hit ANY float32
car rolling at 1e-6 m/s, straight or steered, not only that scenario. The fix floors the
denominator (`tire._FRAC_FLOOR`), which changes forces by < 1e-13 relative.

All checks here run in float32, the library default, where the bug lived.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import dynamics as dyn
from tvsjax import manoeuvres as man
from tvsjax import params, tire
from tvsjax import simulate as sim

TINY = (0.0, 1e-20, 1e-12, 3e-10, 1e-9, 1e-6)


def test_tire_jacobian_finite_at_tiny_slip():
    p = tire.TireParams.per22()
    grid = jnp.asarray([(a, s) for a in TINY for s in TINY] + [(-a, s) for a in TINY for s in TINY])

    def forces(x):
        return jnp.stack(tire.tire_forces(p, 730.0, x[0], x[1], 2.0 / 3.0))

    jf = jax.jit(jax.vmap(jax.jacfwd(forces)))(grid)
    jr = jax.jit(jax.vmap(jax.jacrev(forces)))(grid)
    assert np.all(np.isfinite(np.asarray(jf)))
    assert np.all(np.isfinite(np.asarray(jr)))
    # small-slip stiffness (tire module docstring): dF_x/dS = R'(0)·k_x at the origin (μ_road
    # cancels), R'(0) = ab + cd, k_x = A1·F_z + A2 (TVS_SPEC 4); dF_y/dα = R'(0)·C(F_z). rtol
    # 1e-4: at the largest slip here (1e-6) R's curvature moves it by |b·k|, |d·k| ≈ 3e-5
    a, b, c, d = np.asarray(p.r_coef, dtype=float)
    r0 = a * b + c * d
    kx = 39.8344 * 730.0 + 813.0780
    np.testing.assert_allclose(np.asarray(jf[:, 0, 1]), r0 * kx, rtol=1e-4)
    cy = float(tire.cornering_stiffness(p, 730.0))
    np.testing.assert_allclose(np.asarray(jf[:, 1, 0]), r0 * cy, rtol=1e-4)


def test_plant_step_finite_rolling_to_rest():
    """One 15 ms plant step from rolling straight at tiny speeds, wheels straight or at the
    steering wheel's 120°: finite, still rolling forward, slower (nothing drives it)."""
    pp = dyn.PlantParams.per22()
    speeds = [1e-3, 1e-6, 1e-10, 1e-20, 0.0]
    steers = [0.0, math.radians(120.0), -math.radians(120.0)]
    cases = [(v, s) for v in speeds for s in steers]

    def one(v, s):
        st = dyn.PlantState.initial(v, params=pp)
        return dyn.step(pp, st, dyn.PlantInput(steer=s), 0.015)[0]

    v = jnp.asarray([c[0] for c in cases])
    s = jnp.asarray([c[1] for c in cases])
    new = jax.jit(jax.vmap(one))(v, s)
    for leaf in jax.tree.leaves(new):
        assert np.all(np.isfinite(np.asarray(leaf)))
    vx = np.asarray(new.vx)
    assert np.all(vx >= 0.0)
    assert np.all(vx <= np.asarray(v))


@pytest.fixture(scope="module")
def standstill_runs():
    """The issue's case (step steer from standstill, 112°, μ 0.93) and its neighbours, plus
    step steers that start at a tiny rolling speed (which went NUMERICAL in the first step)."""
    dur = 3.0
    runs = []
    for steer in (112.0, 120.0, -120.0):
        for mu in (0.93, 2.0 / 3.0):
            runs.append((man.step_steer(0.0, steer_deg=steer, t_step=0.5, duration=dur), mu))
    for v0 in (1e-6, 1e-10):
        runs.append((man.step_steer(v0, 120.0, t_step=0.001, step_time=0.014, duration=dur), 0.93))
    scs = [params.set(sim.Scenario.default(m), "plant.mu_road", mu) for m, mu in runs]
    res = sim.simulate_batch(sim.stack_scenarios(scs), sim.SimConfig(duration=dur))
    return jax.tree.map(np.asarray, res)


def test_closed_loop_from_standstill_is_finite(standstill_runs):
    res = standstill_runs
    assert np.all(res.status & int(sim.Status.NUMERICAL) == 0), res.status
    for name in ("vx", "vy", "r", "torque", "fz", "fx", "fy", "slip", "alpha"):
        assert np.all(np.isfinite(getattr(res.trace, name))), name
    for k, v in res.kpis.items():
        assert np.all(np.isfinite(v)), k
    # nothing drives the car (target speed 0): it stays at walking pace at most
    assert np.max(np.abs(res.trace.vx)) < 1.0
