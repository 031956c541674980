"""Gradients at the clips of the loop, float64 (issue 12): the documented one-sided behaviour.

Every clip of the controller and the plant is continuous and piecewise smooth in its inputs,
so its derivative is one-sided at the kink (docstrings of `controller.yaw_reference`,
`controller.torque_bounds`, `controller.step` and `dynamics.motor_torque_limits`): on either
side AD returns the derivative of the active branch, which equals the one-sided finite
difference from that side; at an exact tie JAX returns the mean of the two (0.5·each side,
its convention for min/max/clip). The anti-windup gate w of the PI is a step function of
u_raw (TVS_SPEC 6): the loop's cost jumps where it switches, and AD, differentiating the
pieces, does not see the jump.

Default tests: each clip on its own (cheap, small compiled functions). Slow: the closed-loop
study (`experiments/gradient_limit_study.py`) on short saturated rollouts, AD vs central
differences of the discrete map.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from tvsjax import controller as ctl
from tvsjax import dynamics as dyn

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
