"""Controller stages (TVS_SPEC 6 and 7): yaw reference, load estimate, moment arms, motor
limits, torque bounds, PI with anti-windup, and whole steps through the allocator."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from tvsjax import controller as ctl
from tvsjax.dynamics import motor_rpm_torque_limit

CP = ctl.ControllerParams.per22


def test_yaw_reference_formula_and_limit(x64):
    cp = CP()
    L = 0.7922471 + 0.7828529
    ku = 0.24 / 9.81
    for theta, v in [(0.02, 10.0), (0.1, 15.0), (-0.1, 15.0), (0.2, 5.0)]:
        r_des, r_ref = ctl.yaw_reference(cp, theta, v)
        expect = theta * v / (L + ku * v * v)  # TVS_SPEC 6 (Smith et al. eq. 25)
        assert float(r_des) == pytest.approx(expect, rel=1e-12)
        rmax = PchipInterpolator(np.asarray(cp.yaw_v), np.asarray(cp.yaw_rmax))(v)
        assert float(r_ref) == pytest.approx(math.copysign(min(abs(expect), rmax), expect))
    # spline values at the knots are PER's table
    np.testing.assert_allclose(ctl.yaw_rate_limit(cp, cp.yaw_v), cp.yaw_rmax, rtol=1e-12)
    # held beyond the last knot
    assert float(ctl.yaw_rate_limit(cp, 40.0)) == pytest.approx(0.85)


def test_estimated_loads_balance(x64):
    cp = CP()
    m, g, h = 296.0, ctl.G, 0.295
    v, ax, ay = 15.0, 3.0, 8.0
    fz = np.asarray(ctl.estimated_loads(cp, v, ax, ay))
    down = 0.5 * 1.225 * 2.157 * v * v
    assert fz.sum() == pytest.approx(m * g + down, rel=1e-12)  # vertical equilibrium
    lf, lr, sf, sr = 0.7922471, 0.7828529, 0.647895, 0.62102
    # pitch: rear - front load difference balances m·ax·h about the CoG
    moment = (fz[2] + fz[3]) * lr - (fz[0] + fz[1]) * lf
    static = -(m * g + down) * 0.0  # static loads have zero moment about the CoG
    assert moment == pytest.approx(m * ax * h + static, rel=1e-9)
    # roll: left loads up in a right turn (a_y > 0), total roll moment m·ay·h
    roll = (fz[0] - fz[1]) * sf + (fz[2] - fz[3]) * sr
    assert roll == pytest.approx(m * ay * h, rel=1e-9)


def test_moment_arms_straight_and_spec(x64):
    cp = CP()
    x, y = ctl.moment_arms(cp, 0.0, 0.0)
    np.testing.assert_allclose(x, [0.647895, -0.647895, 0.62102, -0.62102])
    np.testing.assert_allclose(y, [0.7922471, 0.7922471, -0.7828529, -0.7828529])
    tl, tr = 0.25, 0.2
    x, y = ctl.moment_arms(cp, tl, tr)
    # TVS_SPEC 7 x_fl = s_f cos θ_l + l_f sin θ_l ; y_fr = l_f cos θ_r + s_f sin θ_r
    assert float(x[0]) == pytest.approx(0.647895 * math.cos(tl) + 0.7922471 * math.sin(tl))
    assert float(y[1]) == pytest.approx(0.7922471 * math.cos(tr) + 0.647895 * math.sin(tr))


def test_torque_bounds_rules(x64):
    cp = CP()
    fxm = jnp.asarray([2000.0, 300.0, 2000.0, 2000.0])
    omega_m = jnp.asarray([500.0, 500.0, 1000.0, 50.0])
    lb, ub = ctl.torque_bounds(cp, fxm, omega_m, jnp.zeros(4), jnp.zeros(4))
    lb, ub = np.asarray(lb), np.asarray(ub)
    # wheel 0: 25 N·m limit (slip limit 2000/29 = 69, power 15000·0.85/500 = 25.5)
    assert ub[0] == pytest.approx(25.0) and lb[0] == pytest.approx(-25.0)
    # wheel 1: slip limit 300/29
    assert ub[1] == pytest.approx(300 / 29) and lb[1] == pytest.approx(-300 / 29)
    # wheel 2: power limit 15000·0.85/1000 = 12.75; rpm 9549 gives about 5.2 N·m < 12.75
    assert ub[2] == pytest.approx(float(motor_rpm_torque_limit(1000.0)))
    assert lb[2] == pytest.approx(-12.75)
    # wheel 3: below 85 rad/s no negative torque: lb := 0.001
    assert lb[3] == pytest.approx(0.001)
    # mechanical brake torque eats the slip limit; floored at 0
    lb, ub = ctl.torque_bounds(cp, fxm, omega_m, jnp.full(4, 600.0), jnp.zeros(4))
    assert float(ub[1]) == 0.0
    # motor response limit with τ = 20 ms around a previous torque of 10 N·m
    cp_tau = CP(tau_motor=jnp.asarray(0.02))
    lb, ub = ctl.torque_bounds(cp_tau, fxm, omega_m, jnp.zeros(4), jnp.full(4, 10.0))
    decay = math.exp(-0.015 / 0.02)
    assert float(ub[0]) == pytest.approx(25 * (1 - decay) + 10 * decay)
    assert float(lb[0]) == pytest.approx(-25 * (1 - decay) + 10 * decay)


def _meas(vx=12.0, vy=0.0, r=0.0, sw=0.0, ax=0.0, ay=0.0):
    return ctl.Measurement(
        vx=jnp.asarray(vx),
        vy=jnp.asarray(vy),
        r=jnp.asarray(r),
        omega=jnp.full(4, vx / 0.2228169),
        ax=jnp.asarray(ax),
        ay=jnp.asarray(ay),
        steer_wheel=jnp.asarray(sw),
    )


def test_pi_first_step_and_antiwindup(x64):
    cp = CP()
    st = ctl.ControllerState.initial()
    meas = _meas(sw=math.radians(30.0))
    new, out = ctl.step(cp, st, meas, 0.3, 0.0, allocation=ctl.Allocation.EQUAL)
    e = float(out.error)
    # TVS_SPEC 6 discrete PI: x_I = f·I·e·w0 (w0 = 1), x_T = 0 (no history), u = P·e + x_I
    assert e > 0
    assert float(new.x_i) == pytest.approx(0.015 * 30 * e)
    u_raw = 30 * e + 0.015 * 30 * e
    assert float(out.u) == pytest.approx(min(u_raw, float(out.u)))
    # a huge error saturates: u is clamped at a⁺ and integration stops (w = 0)
    meas = _meas(sw=math.radians(30.0), r=-3.0)
    new, out = ctl.step(cp, st, meas, 0.3, 0.0, allocation=ctl.Allocation.EQUAL)
    assert float(out.wound_up) == 1.0 and float(new.w) == 0.0
    x, y = ctl.moment_arms(cp, *ctl._steering.tire_angles(cp.steering, meas.steer_wheel))
    coef = np.asarray(x) * np.asarray(cp.c_t2f) / 75.0
    a_hi = np.sum(np.maximum(coef * np.asarray(out.lb), coef * np.asarray(out.ub)))
    a_hi += float(jnp.sum(y * out.fy_est)) / 75.0
    assert float(out.u) == pytest.approx(a_hi, rel=1e-9)
    # next step: the integrator does not grow while wound up
    new2, _ = ctl.step(cp, new, meas, 0.3, 0.0, allocation=ctl.Allocation.EQUAL)
    assert float(new2.x_i) == pytest.approx(float(new.x_i))


def test_equal_split_baseline(x64):
    cp = CP()
    st = ctl.ControllerState.initial()
    _, out = ctl.step(cp, st, _meas(vx=5.0), 0.2, 0.0, allocation=ctl.Allocation.EQUAL)
    np.testing.assert_allclose(out.torque, 0.2 * 25.0)  # d·T_max each, within all limits
    # power-limited at speed: Σ T·ω_m/η_m <= d·P_batt
    _, out = ctl.step(cp, st, _meas(vx=25.0), 0.3, 0.0, allocation=ctl.Allocation.EQUAL)
    omega_m = np.asarray(cp.gear) * 25.0 / 0.2228169
    assert np.sum(np.asarray(out.torque) * omega_m) / 0.85 == pytest.approx(0.3 * 60e3, rel=1e-9)
    # braking below the regen speed: zero torque
    _, out = ctl.step(cp, st, _meas(vx=2.0), -0.8, 3.0, allocation=ctl.Allocation.EQUAL)
    np.testing.assert_array_equal(np.asarray(out.torque), 0.0)


def test_tv_step_yaw_moment_and_limits(x64):
    cp = CP()
    st = ctl.ControllerState.initial()
    meas = _meas(vx=12.0, sw=math.radians(40.0), ay=3.0)
    _, out = ctl.step(cp, st, meas, 0.4, 0.0)
    t = np.asarray(out.torque)
    assert np.all(t <= np.asarray(out.ub) + 1e-6) and np.all(t >= np.asarray(out.lb) - 1e-6)
    # the yaw equality of TVS_SPEC 7 holds when u is reachable
    assert float(out.a_ach) == pytest.approx(float(out.u), abs=1e-3)
    # more yaw acceleration demanded (higher P gain, same error) moves torque to the left
    # (outer) wheels: M_z = Σ x_i·F_xi with x_fl, x_rl > 0 (TVS_SPEC 7)
    _, out2 = ctl.step(CP(p_gain=jnp.asarray(45.0)), st, meas, 0.4, 0.0)
    t2 = np.asarray(out2.torque)
    assert float(out2.u) > float(out.u)
    assert (t2[0] + t2[2]) - (t2[1] + t2[3]) > (t[0] + t[2]) - (t[1] + t[3]) + 1.0
    # mirror: steering left mirrors the torques
    meas_m = _meas(vx=12.0, sw=-math.radians(40.0), ay=-3.0)
    _, out_m = ctl.step(cp, st, meas_m, 0.4, 0.0)
    np.testing.assert_allclose(np.asarray(out_m.torque)[[1, 0, 3, 2]], t, atol=1e-4)


def test_step_gradients_finite_at_standstill(x64):
    cp = CP()
    st = ctl.ControllerState.initial()

    def f(cp, vx):
        _, out = ctl.step(cp, st, _meas(vx=vx, sw=0.1), 0.5, 0.0)
        return jnp.sum(out.torque) + out.u

    g = jax.grad(f, argnums=(0, 1))(cp, 0.0)
    for leaf in jax.tree.leaves(g):
        assert np.all(np.isfinite(np.asarray(leaf)))


# --- issue 10: yaw-limit forms, smooth saturation, presets, wind-up/chatter KPIs ----------------


def test_smooth_saturation_converges_to_the_hard_clip():
    from tvsjax.controller import saturate

    r = jnp.linspace(-3.0, 3.0, 601)
    hard = np.clip(np.asarray(r), -1.2, 1.2)
    np.testing.assert_array_equal(np.asarray(saturate(r, 1.2, 0.0)), hard)  # n = 0: the clip
    prev = np.inf
    for n in (4.0, 16.0, 64.0, 256.0):
        err = np.max(np.abs(np.asarray(saturate(r, 1.2, n)) - hard))
        # closed form: the largest gap is at |r_des| = r_max, r_max·(1 − 2^(−1/n))
        assert err <= 1.2 * (1 - 2 ** (-1 / n)) * (1 + 1e-4) + 1e-6
        assert err < prev
        prev = err
    # a smooth limit passes a gradient to r_max where the clip does not bind
    g = jax.grad(lambda rm: saturate(0.5, rm, 8.0))(1.2)
    assert float(g) > 0 and float(jax.grad(lambda rm: saturate(0.5, rm, 0.0))(1.2)) == 0.0


def test_friction_form_and_march_preset_follow_spec_6(x64):
    from tvsjax.controller import ControllerParams, G, yaw_limit_table, yaw_rate_limit

    cp = ControllerParams.preset("per22_march")
    # TVS_SPEC 6 (March 2022): P/I/T = 10/0/0, no K_u term, r_max = 0.8·μ(V)·g/V
    assert (float(cp.p_gain), float(cp.i_gain), float(cp.t_gain), float(cp.ku)) == (10, 0, 0, 0)
    assert cp.yaw_form == "friction"
    mu = dict(zip([0, 6, 9, 12, 15, 18, 21, 25, 31],
                  [1.9, 1.9, 1.875, 1.85, 1.8, 1.725, 1.65, 1.5, 1.5], strict=True))
    for v in (6.0, 9.0, 12.0, 15.0, 25.0):  # μ knots: the PCHIP passes through them
        assert float(yaw_rate_limit(cp, v)) == pytest.approx(0.8 * mu[int(v)] * G / v, rel=1e-9)
    # exported at PER's V_target knots (max_yaw_field): the same closed form
    tab = np.asarray(yaw_limit_table(cp))
    assert tab[3] == pytest.approx(0.8 * 1.875 * G / 9.0, rel=1e-9)
    assert np.isfinite(tab[0])  # V = 0: 1/V floored (FRICTION_V_MIN)
    # PER22's table form is unchanged
    cp0 = ControllerParams.per22()
    assert float(yaw_rate_limit(cp0, 9.0)) == pytest.approx(1.66)
    with pytest.raises(ValueError, match="unknown controller preset"):
        ControllerParams.preset("per23")


def test_march_preset_round_trips_through_toml_and_export(tmp_path):
    import tomllib

    from tvsjax import config, export
    from tvsjax.tuning.report import controller_dict

    doc = config.default_document()
    doc["controller"] = {"preset": "per22_march"}
    cfg = config.parse_config(doc)
    text = config.dump_config(cfg)
    cfg2 = config.parse_config(tomllib.loads(text))
    cp = jax.tree.map(lambda a: a[0], config.build_job(cfg2).scenarios.controller)
    assert cp.yaw_form == "friction" and float(cp.p_gain) == 10.0 and float(cp.ku) == 0.0
    with pytest.raises(Exception, match="controller.preset"):
        config.parse_config({**doc, "controller": {"preset": "nope"}})
    # export: PER's max_yaw_field holds the friction ceiling sampled at V_target
    from tvsjax.controller import yaw_limit_table

    table = controller_dict(cp)
    cp_back = export.controller_from_result({"controller": table})
    np.testing.assert_allclose(np.asarray(cp_back.yaw_rmax), np.asarray(yaw_limit_table(cp)),
                               rtol=1e-6)


def _trace_with(torque, wound_up):
    from tvsjax.kpis import Trace

    n = torque.shape[0]
    z = jnp.zeros(n)
    z4 = jnp.zeros((n, 4))
    return Trace(t=0.015 * jnp.arange(1, n + 1), x=z, y=z, psi=z, vx=z + 6.0, vy=z, r=z, ax=z,
                 ay=z, distance=z, steer_wheel=z, delta=z, r_ref=z, r_des=z, torque=torque,
                 lb=z4, ub=z4, fz=z4, fx=z4, fy=z4, alpha=z4, slip=z4, utilisation=z4, power=z,
                 energy=z, pedal=z, brake_pressure=z, target_speed=z,
                 alloc_status=jnp.zeros(n, int), wound_up=wound_up)


def test_chatter_and_windup_kpis_on_a_recorded_sequence():
    from tvsjax.kpis import compute

    # a recorded torque sequence: FL alternates 0, 2, 0, 2, ... N·m; the rest constant
    n = 20
    tq = np.zeros((n, 4))
    tq[1::2, 0] = 2.0
    wound = np.zeros(n)
    wound[:5] = 1.0
    k = compute(_trace_with(jnp.asarray(tq), jnp.asarray(wound)), jnp.asarray(n * 0.015),
                jnp.asarray(0.0), jnp.asarray(1.575))
    # by hand: 19 steps of |ΔT| = 2 on one motor of four -> mean |ΔT| = 2·19/(4·19) = 0.5 N·m
    assert float(k["torque_step_mean"]) == pytest.approx(0.5)
    assert float(k["torque_chatter"]) == pytest.approx(2.0 * 19 / (n * 0.015))
    assert float(k["windup_fraction"]) == pytest.approx(5 / 20)


def test_power_row_at_free_rolling_wheel_speeds(x64):
    # `power_speed = "free_rolling"` (the tvsjax preset): the power row's slopes come from the
    # free-rolling wheel speeds g·v_long/r_eff (kinematics of the measured body motion), not
    # from the measured ω, which a motor's own torque raises through its slip within one step
    # (controller.POWER_SPEEDS). Source: power_slopes (TVS_SPEC 7 note), s⁺ = ω/η for ω ≥ 0.
    from tvsjax.allocator import power_slopes
    from tvsjax.kinematics import wheel_slip
    from tvsjax.steering import tire_angles

    cp = ctl.ControllerParams.preset("tvsjax")
    assert cp.power_row == "loss_aware" and cp.power_speed == "free_rolling"
    st = ctl.ControllerState.initial()
    meas = _meas(vx=12.0, sw=math.radians(20.0), ay=3.0, r=0.3)
    meas = ctl.Measurement(**{**vars(meas), "omega": meas.omega * jnp.asarray([1.08, 1.0, 1.03,
                                                                             1.0])})
    _, out = ctl.step(cp, st, meas, 0.3, 0.0)
    th_l, th_r = tire_angles(cp.steering, meas.steer_wheel)
    steer4 = jnp.stack([th_l, th_r, 0.0, 0.0])
    v_long = wheel_slip(cp.geometry, meas.vx, meas.vy, meas.r, steer4, meas.omega,
                        cp.r_eff).v_long
    s_pos, _ = power_slopes(cp.gear * v_long / cp.r_eff, cp.eta_m)
    np.testing.assert_allclose(np.asarray(out.problem.p_coef), np.asarray(s_pos), rtol=1e-9)
    # PER22 (measured): the slopes of the measured speeds, which differ by the slip
    _, out_m = ctl.step(ctl.ControllerParams.per22(power_row="loss_aware"), st, meas, 0.3, 0.0)
    s_meas, _ = power_slopes(cp.gear * meas.omega, cp.eta_m)
    np.testing.assert_allclose(np.asarray(out_m.problem.p_coef), np.asarray(s_meas), rtol=1e-9)
    assert float(out_m.problem.p_coef[0]) > 1.05 * float(out.problem.p_coef[0])
    with pytest.raises(ValueError, match="power_speed"):
        ctl.ControllerParams.per22(power_speed="slip")
