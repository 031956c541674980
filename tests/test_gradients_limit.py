"""Gradients at the clips of the loop, float64 (issue 12): the documented one-sided behaviour.

Every clip of the controller and the plant is continuous and piecewise smooth in its inputs,
so its derivative is one-sided at the kink (docstrings of `controller.yaw_reference`,
`controller.torque_bounds`, `controller.step` and `dynamics.motor_torque_limits`): on either
side AD returns the derivative of the active branch, which equals the one-sided finite
difference from that side; at an exact tie JAX returns the mean of the two (0.5·each side,
its convention for min/max/clip). The anti-windup gate w of the PI is a step function of
u_raw (TVS_SPEC 6): the loop's cost jumps where it switches, and AD, differentiating the
pieces, does not see the jump.

Default tests: each clip on its own (cheap, small compiled functions), PER's yaw-table
plateau (a kink in the table values), and the allocation under the clamp, whose derivative
must not depend on rounding. Slow: the closed-loop study (`experiments/gradient_limit_study.py`)
on short saturated rollouts, AD vs central differences of the discrete map, and the default
job's at-the-limit turn at 3 s (forward vs reverse mode vs the difference).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import allocator as al
from tvsjax import controller as ctl
from tvsjax import dynamics as dyn
from tvsjax.allocation.cases import C_T2F, ETA_M, P_BATT, P_REGEN, J, arms

H = 1e-7


def _one_sided(f, x, h=H):
    f0 = f(x)
    return (f(x + h) - f0) / h, (f0 - f(x - h)) / h


def test_yaw_reference_clip_is_one_sided(x64):
    cp = ctl.ControllerParams.per22()
    v = 20.0
    slope = v / (float(cp.geometry.wheelbase) + float(cp.ku) * v * v)  # dr_des/dθ, TVS_SPEC 6
    r_max = float(ctl.yaw_rate_limit(cp, v))
    theta_tie = r_max / slope
    r_ref = lambda th: float(ctl.yaw_reference(cp, th, v)[1])
    g = jax.grad(lambda th: ctl.yaw_reference(cp, th, v)[1])
    # below the limit: the linear reference; above: clipped, derivative 0
    assert float(g(0.5 * theta_tie)) == pytest.approx(slope, rel=1e-12)
    assert float(g(1.5 * theta_tie)) == 0.0
    fwd, bwd = _one_sided(r_ref, 0.999 * theta_tie)
    assert bwd == pytest.approx(slope, rel=1e-6) and fwd == pytest.approx(slope, rel=1e-6)
    # at an exact tie (flat r_max spline equal to r_des) JAX's clip takes the mean of the sides
    th = 0.3
    cp_tie = ctl.ControllerParams.per22(yaw_rmax=jnp.full(10, th * slope))
    assert float(ctl.yaw_reference(cp_tie, th, v)[0]) == float(ctl.yaw_rate_limit(cp_tie, v))
    fwd, bwd = _one_sided(lambda t: float(ctl.yaw_reference(cp_tie, t, v)[1]), th)
    assert fwd == pytest.approx(0.0, abs=1e-6) and bwd == pytest.approx(slope, rel=1e-6)
    g_tie = float(jax.grad(lambda t: ctl.yaw_reference(cp_tie, t, v)[1])(th))
    assert g_tie == pytest.approx(0.5 * (fwd + bwd), rel=1e-6)
    # the limit itself: dr_ref/dr_max = 1 when clipped (here through the spline's knots)
    gk = jax.grad(lambda y: ctl.yaw_reference(ctl.ControllerParams.per22(yaw_rmax=y), 2.0, v)[1])
    assert float(jnp.sum(gk(cp.yaw_rmax))) == pytest.approx(1.0, rel=1e-9)


def test_slip_limit_is_one_sided(x64):
    cp = ctl.ControllerParams.per22()
    # motor at 600 rad/s (5730 rpm): T_PL = 15 kW·0.85/600 = 21.25 N·m binds below T_max = 25
    # and T_RPM = 25.9 (TVS_SPEC 7), so ub = min(T_SL, T_PL)
    omega_m = jnp.full(4, 600.0)
    t_prev = jnp.zeros(4)
    c = float(cp.c_t2f[0])
    t_pl = float(cp.p_max * cp.eta_m / 600.0)

    def ub(fx, brake=0.0):
        b = jnp.full(4, brake)
        return ctl.torque_bounds(cp, jnp.full(4, fx), omega_m, b, t_prev)[1][0]

    g = jax.grad(ub)
    assert float(ub(2000.0)) == pytest.approx(t_pl, rel=1e-12)
    # T_SL = F_xmax/C_T2F below T_PL: slope 1/C_T2F; above: T_PL binds, slope 0
    assert float(g(300.0)) == pytest.approx(1.0 / c, rel=1e-12)
    assert float(g(2000.0)) == 0.0
    fx_tie = t_pl * c
    for x, slope in ((fx_tie * (1 - 1e-6), 1.0 / c), (fx_tie * (1 + 1e-6), 0.0)):
        assert float(g(x)) == pytest.approx(slope, rel=1e-12, abs=1e-15)
    fwd, bwd = _one_sided(lambda x: float(ub(x)), fx_tie, h=1e-5)
    assert fwd == pytest.approx(0.0, abs=1e-8) and bwd == pytest.approx(1.0 / c, rel=1e-5)
    # the floor at 0 (brake torque 200 N·m = 897.6 N at R_eff, more than the grip): 0 there
    gb = jax.grad(lambda fx: ub(fx, 200.0))
    assert float(ub(500.0, 200.0)) == 0.0
    assert float(gb(500.0)) == 0.0
    assert float(gb(1200.0)) == pytest.approx(1.0 / c, rel=1e-12)


def test_anti_windup_clamp_is_one_sided(x64):
    """u = clip(u_raw, a⁻, a⁺): du/dP = e inside, 0 when clamped; w (the integrator gate)
    switches 1 -> 0 there, a step in the next period's integral, not seen by AD."""
    meas = ctl.Measurement(
        vx=jnp.asarray(15.0), vy=jnp.asarray(0.0), r=jnp.asarray(0.0),
        omega=jnp.full(4, 15.0 / 0.2228169), ax=jnp.asarray(0.0), ay=jnp.asarray(0.0),
        steer_wheel=jnp.asarray(math.radians(30.0)),
    )
    st0 = ctl.ControllerState.initial()

    @jax.jit
    def out(p):
        c = ctl.ControllerParams.per22(p_gain=p)
        return ctl.step(c, st0, meas, 0.0, 0.0)[1]

    e = float(out(30.0).error)
    assert e > 0.1  # a right turn demanded, not yet yawing
    # find the clamp: u_raw = P·e + c0 (c0: the first step's integral) against a⁺
    c0 = float(out(0.0).u)
    a_hi = float(out(1e4).u)
    assert a_hi > c0 > 0
    p_tie = (a_hi - c0) / e
    assert float(out(0.5 * p_tie).wound_up) == 0.0 and float(out(2.0 * p_tie).wound_up) == 1.0
    gu = jax.jit(jax.grad(lambda p: out(p).u))
    assert float(gu(0.5 * p_tie)) == pytest.approx(e, rel=1e-9)
    assert float(gu(2.0 * p_tie)) == 0.0
    fwd, bwd = _one_sided(lambda p: float(out(p).u), p_tie, h=1e-6)
    assert bwd == pytest.approx(e, rel=1e-5) and abs(fwd) < 1e-5 * e


def test_plant_motor_clip_is_one_sided(x64):
    """The plant clips the command to ±min(T_max, P·η/|ω_m|) (and T_RPM above): the speed
    after one step has derivative 0 w.r.t. a command beyond the limit and w.r.t. the limit
    itself inside it."""
    # one linearly implicit Euler substep: the same clip, a much smaller program to compile
    kw = dict(n_substeps=1, integrator="euler")
    st = dyn.PlantState.initial(10.0, params=dyn.PlantParams.per22(**kw))

    def vx(cmd, t_max):
        p = dyn.PlantParams.per22(t_max=t_max, **kw)
        return dyn.step(p, st, dyn.PlantInput(torque=cmd), 0.015)[0].vx

    g = jax.jit(jax.grad(vx, argnums=(0, 1)))
    g_in = [float(x) for x in g(10.0, 25.0)]
    g_out = [float(x) for x in g(40.0, 25.0)]
    assert g_in[0] > 0 and g_in[1] == 0.0  # inside: the command acts, the limit does not
    assert g_out[0] == 0.0 and g_out[1] == pytest.approx(g_in[0], rel=0.2)  # clipped
    f = jax.jit(vx)
    fwd, bwd = _one_sided(lambda c: float(f(c, 25.0)), 25.0, h=1e-4)
    assert abs(fwd) < 1e-3 * bwd and bwd > 0


def test_yaw_table_plateau_is_one_sided(x64):
    """PER22's table repeats 1.34 rad/s at 0, 3 and 6 m/s. The monotone PCHIP (interpax) sets
    a knot's slope to 0 where a neighbouring secant is 0, and to a harmonic mean where both
    secants have one sign, so r_max(V) between 6 and 9 m/s is not differentiable in those
    table values: the one-sided differences differ, and AD returns one of them per entry.
    Once the plateau is broken (the tuner's first step does it) the derivative is the
    ordinary one."""
    base = ctl.ControllerParams.per22().yaw_rmax
    assert float(base[0]) == float(base[1]) == float(base[2])  # the plateau
    v = 7.5

    def f(y):
        return ctl.yaw_rate_limit(ctl.ControllerParams.per22(yaw_rmax=y), v)

    g = jax.jit(jax.grad(f))
    e2 = jnp.zeros(10).at[2].set(1.0)
    fwd, bwd = _one_sided(lambda s: float(f(base + s * e2)), 0.0)
    assert abs(fwd - bwd) > 0.1  # a kink, not rounding
    ad = float(g(base)[2])
    assert min(abs(ad - fwd), abs(ad - bwd)) < 1e-6
    off = base.at[2].add(1e-3)
    fwd, bwd = _one_sided(lambda s: float(f(off + s * e2)), 0.0)
    assert fwd == pytest.approx(bwd, rel=1e-5)
    assert float(g(off)[2]) == pytest.approx(0.5 * (fwd + bwd), rel=1e-5)


def _clamped_allocation(x, nudge, end, power_row, dtype, result=False):
    """The torques `controller.step` allocates while its anti-windup clamp holds u at a⁺
    (`end` +1) or a⁻ (-1), as a function of x [-], which moves the motor bounds and the lateral
    forces. a± is summed as controller.step sums it (TVS_SPEC 6), then moved by `nudge` ulp
    without a derivative: all that rounding does to it. Wheel 0's slip limit is
    T = max(40x, 0) = 0 at x = 0, a point box [-T, T] whose ends have different derivatives
    (JAX's 0.5 at the tie), as on a front wheel at its friction limit. `result`: the whole
    `AllocationResult` instead of the torques."""
    ax, ay = (jnp.asarray(a, dtype) for a in arms(np.float64(0.12), np.float64(0.11)))
    c = jnp.asarray(C_T2F, dtype)
    t0 = jnp.maximum(40.0 * x, 0.0)
    lb = jnp.stack([-t0, -25.0 + 3.0 * x, -20.0 - 2.0 * x, -25.0 + 0.0 * x])
    ub = jnp.stack([t0, 25.0 - 1.0 * x, 20.0 + 4.0 * x, 25.0 - 5.0 * x])
    fy = jnp.asarray([900.0, 700.0, 1000.0, 800.0], dtype) * (1.0 + 0.1 * x)
    coef = ax * c / J
    pick = jnp.maximum if end > 0 else jnp.minimum
    u = jnp.sum(pick(coef * lb, coef * ub)) + jnp.sum(ay * fy) / J
    u = u + jax.lax.stop_gradient(nudge * jnp.abs(u) * jnp.finfo(dtype).eps)
    prob = al.build_problem(
        lb=lb, ub=ub, omega_m=jnp.asarray([160.0, 200.0, 180.0, 240.0], dtype), c_t2f=c,
        arm_x=ax, arm_y=ay, fy=fy, J=J, u=u, d=jnp.asarray(0.6, dtype), p_batt=P_BATT,
        p_regen=P_REGEN, eta_m=ETA_M, t_prev=jnp.zeros(4, dtype), power_row=power_row)
    res = al.solve(prob)
    return res if result else res.torque


@pytest.mark.parametrize(("power_row", "end", "dtype"), [
    ("per22", 1, "float64"), ("per22", -1, "float64"), ("loss_aware", 1, "float64"),
    ("loss_aware", -1, "float64"), ("loss_aware", -1, "float32")])
def test_clamped_yaw_target_has_one_derivative_whatever_the_rounding(power_row, end, dtype):
    """While the anti-windup clamp holds, u equals an end of the allocator's yaw range in exact
    arithmetic, computed along another path: a tie that rounding decides by a few ulp. The
    allocation's derivative must not depend on how it falls (it did: forward and reverse mode
    of the same loop, compiled differently, disagreed by 2 % on the default job's 16 m/s
    turn; `allocation.solver._levels`). Reference: the same function nudged 0 ulp."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        f = jax.jit(lambda x, n: jax.jvp(
            lambda y: _clamped_allocation(y, n, end, power_row, dt), (x,), (jnp.ones((), dt),)))
        x0 = jnp.zeros((), dt)
        t_ref, d_ref = f(x0, jnp.zeros((), dt))
        assert np.all(np.isfinite(np.asarray(d_ref)))
        for n in (-3.0, -1.0, 1.0, 3.0):
            t, d = f(x0, jnp.asarray(n, dt))
            np.testing.assert_allclose(np.asarray(t), np.asarray(t_ref), atol=1e-4)
            np.testing.assert_allclose(np.asarray(d), np.asarray(d_ref),
                                       rtol=1e-9 if dtype == "float64" else 1e-5, atol=1e-9)


def test_target_inside_the_range_is_never_reported_relaxed():
    """A target just inside a range end is snapped to it (above), by at most 16 ulp of the
    row's magnitudes, which in float32 can exceed `AllocatorConfig.relax_tol` (1e-5 scaled):
    YAW_RELAXED must still mean that the target lay OUTSIDE the range (tvsjax.allocator), so
    no nudge inwards (1-200 ulp of u) may set it, and a nudge well outwards (2000 ulp, ~1e-4
    scaled) must."""
    dt = jnp.dtype("float32")
    relaxed = int(al.AllocStatus.YAW_RELAXED)

    @jax.jit
    def status(n):
        return _clamped_allocation(jnp.zeros((), dt), n, 1, "per22", dt, result=True).status

    inside = [int(status(jnp.asarray(-n, dt))) & relaxed for n in range(1, 201)]
    assert not any(inside)
    assert int(status(jnp.asarray(2000.0, dt))) & relaxed  # outside by ~1e-4 scaled


# --- closed loop (slow) -----------------------------------------------------------------------


def _study():
    path = Path(__file__).resolve().parents[1] / "experiments" / "gradient_limit_study.py"
    spec = importlib.util.spec_from_file_location("gradient_limit_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_closed_loop_ad_matches_switch_free_differences(x64):
    """AD vs central differences of the discrete closed-loop map on short saturated rollouts:
    wherever some step h gives a switch-free pair (the same active set at θ ± h in every
    controller step), the central difference there agrees with AD (to FD truncation and
    float64 round-off)."""
    mod = _study()
    s = mod.study(0.6, ["antiwindup", "rmax_clip", "slip_limit", "smooth"], log=lambda *_: None)
    checked = 0
    for r in s["rows"]:
        free = [(h, c) for h, c in r["central"].items() if c["switches"] == 0]
        free = [(h, c) for h, c in free if float(h) <= 1e-3 and float(h) >= 1e-7]
        if not free:
            continue
        best = min(c["rel_err"] if abs(r["ad"]) > 1e-9 else abs(c["fd"]) for _, c in free)
        assert best < 1e-4, (r["case"], r["param"], r["ad"], r["central"])
        checked += 1
    assert checked >= 0.5 * len(s["rows"])


@pytest.mark.slow  # 4 compilations of a 3 s float64 closed loop: ~80 s on 2 cores
def test_at_the_limit_turn_has_one_exact_gradient(x64):
    """The default job's 16 m/s turn at 3 s (anti-windup clamp held 1.35-2.75 s, a front
    wheel at its friction limit, speed not held): forward mode, reverse mode with and without
    the period checkpoint, and a central difference of the discrete map agree, with the exact
    derivative (W differentiated), at θ = 0 along a random direction that leaves PER's yaw
    table alone (its plateau is a kink, see above). Before the clamp's tie and stage A's free
    multiplier were decided without rounding (`allocation.solver`), this failed (reverse mode
    2 % off forward mode along the full direction). Measured: forward -0.3726961904, reverse
    equal to 3e-12 (both), the difference 2e-9 off (h = 1e-5)."""
    import dataclasses

    from tvsjax import tune
    from tvsjax.tuning import step as tstep

    spec = tune.default_spec()
    objective, _ = tstep._static(spec)
    job = tune._config.build_job(spec.train)
    i = job.names.index("constant_velocity_turn_0_speed16")
    s = jax.tree.map(lambda a: a[i], job.scenarios)
    theta = tune.init_theta(spec.names, s.controller)
    rng = np.random.default_rng(0)
    d = {k: jnp.asarray(rng.normal(size=np.shape(v))) for k, v in theta.items()}
    d["yaw_rmax"] = jnp.zeros_like(d["yaw_rmax"])  # PER's plateau (see above): not along it
    sharp = spec.tune["sharpness_start"]

    def total(th, checkpoint=True):
        cfg = dataclasses.replace(job.sim_config, duration=3.0, checkpoint=checkpoint)
        return tstep._scenario_total(th, s, sharp, cfg, dict(objective))[0]

    def along(g):
        return sum(float(jnp.sum(g[k] * d[k])) for k in theta)

    jvp = float(jax.jit(lambda th: jax.jvp(total, (th,), (d,))[1])(theta))
    vjp = along(jax.jit(jax.grad(total))(theta))
    vjp_plain = along(jax.jit(jax.grad(lambda th: total(th, False)))(theta))
    f = jax.jit(total)
    h = 1e-5
    fd = float(f({k: theta[k] + h * d[k] for k in theta})
               - f({k: theta[k] - h * d[k] for k in theta})) / (2 * h)
    assert abs(jvp) > 0.1
    assert vjp == pytest.approx(jvp, rel=1e-9)
    assert vjp_plain == pytest.approx(jvp, rel=1e-9)
    assert jvp == pytest.approx(fd, rel=1e-6)
