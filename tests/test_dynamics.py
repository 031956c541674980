"""Plant physics (tvsjax.dynamics): closed-form limits, symmetry, energy, convergence, numerics.

Every expected number states where it comes from: TVS_SPEC sections, closed-form vehicle
dynamics, or the plant's own parameters.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import dynamics as D
from tvsjax import kinematics, steering, tire

DT = 0.015  # controller period, TVS_SPEC 1
SIM = jax.jit(D.simulate_open_loop)


def constant_inputs(n, steer=0.0, torque=0.0, brake=0.0):
    return D.PlantInput(
        steer=jnp.full((n,), steer),
        torque=jnp.broadcast_to(jnp.asarray(torque, dtype=float), (n, 4)),
        brake=jnp.full((n,), brake),
    )


def speed_hold_run(params, v, steer_wheel, n_steps, ramp=0.5):
    """Steer ramp to `steer_wheel` [rad] over `ramp` s at constant speed `v` (equal torque on
    all four motors from a proportional speed hold); returns the state and output series."""

    def body(st, k):
        t = k * DT
        sw = steer_wheel * jnp.clip(t / ramp, 0.0, 1.0)
        tq = jnp.clip(20.0 * (v - st.vx) + 3.0, -25.0, 25.0)
        st, out = D.step(params, st, D.PlantInput(sw, jnp.full(4, tq), 0.0), DT)
        return st, (st, out)

    return jax.lax.scan(body, D.PlantState.initial(v, params), jnp.arange(n_steps))


# --- motor, loads, kinematics -----------------------------------------------------------------


def test_motor_rpm_curve_matches_spec():
    # TVS_SPEC 7: 25.9 N·m below 7000 rpm, 17.4 at 8000, 9.2 at 9000, 1.9 at 10000, 0 at 10452.
    rpm = jnp.asarray([0.0, 3000.0, 6900.0, 8000.0, 9000.0, 10000.0, 10452.0, 12000.0])
    t = np.asarray(D.motor_rpm_torque_limit(rpm * 2 * math.pi / 60))
    np.testing.assert_allclose(t, [25.93, 25.93, 25.93, 17.4, 9.2, 1.9, 0.0, 0.0], atol=0.06)
    # continuous at the 7000-rpm knee (Decision in the docstring) and finite gradients anywhere
    w = jnp.linspace(0.0, 1300.0, 20001)
    t = np.asarray(D.motor_rpm_torque_limit(w))
    assert np.max(np.abs(np.diff(t))) < 0.01  # max slope 0.07 N·m per rad/s near the cut-off
    g = jax.vmap(jax.grad(D.motor_rpm_torque_limit))(w)
    assert np.all(np.isfinite(np.asarray(g)))


def test_motor_limits_power_and_torque():
    p = D.PlantParams.per22()
    # below the power corner (P·η_m/25 = 510 rad/s, TVS_SPEC 1/7) the 25 N·m limit holds
    lo, hi = D.motor_torque_limits(p, jnp.asarray([0.0, 300.0, 800.0]))
    np.testing.assert_allclose(lo, [-25.0, -25.0, -15000 * 0.85 / 800], rtol=1e-6)
    t_rpm = float(D.motor_rpm_torque_limit(800.0))
    np.testing.assert_allclose(hi, [25.0, 25.0, min(15000 * 0.85 / 800, t_rpm)], rtol=1e-6)


def test_static_and_aero_loads(x64):
    p = D.PlantParams.per22()
    m, g, lf, lr = 296.0, 9.81, 0.7922471, 0.7828529
    fz = np.asarray(D.wheel_loads(p, 0.0, 0.0, 0.0))
    # weight split by the axle distances (TVS_SPEC 1)
    np.testing.assert_allclose(fz[:2], m * g * lr / (lf + lr) / 2, rtol=1e-12)
    np.testing.assert_allclose(fz[2:], m * g * lf / (lf + lr) / 2, rtol=1e-12)
    # at 20 m/s: total load = weight + downforce ½ρC_lA v², CoP at the CoG
    v = 20.0
    fz = np.asarray(D.wheel_loads(p, v, 0.0, 0.0))
    down = 0.5 * 1.225 * 2.157 * v**2
    assert fz.sum() == pytest.approx(m * g + down, rel=1e-12)
    # longitudinal transfer at a_x = 5 m/s²: h(m·a_x + D)/L to the rear axle
    # the drag (at CoG height) pitches h·D/L onto the rear axle at constant speed
    drag = 0.5 * 1.225 * 1.174 * v**2
    rear_static = (m * g * lf + down * lf) / (lf + lr)
    assert fz[2:].sum() - rear_static == pytest.approx(0.295 * drag / (lf + lr), rel=1e-9)
    # longitudinal transfer at a_x = 5 m/s²: a further h·m·a_x/L to the rear axle
    fz2 = np.asarray(D.wheel_loads(p, v, 5.0, 0.0))
    assert fz2[2:].sum() - fz[2:].sum() == pytest.approx(0.295 * m * 5 / (lf + lr), rel=1e-9)
    # lateral transfer at a_y = 10 m/s² (right turn): outer (left) wheels gain, split 50/50
    fz3 = np.asarray(D.wheel_loads(p, v, 0.0, 10.0))
    dfront = 0.5 * m * 10.0 * 0.295 / (2 * 0.647895)
    assert fz3[0] - fz[0] == pytest.approx(dfront) and fz[1] - fz3[1] == pytest.approx(dfront)
    assert fz3.sum() == pytest.approx(fz.sum())


def test_wheel_slip_matches_kinematics_module(x64):
    p = D.PlantParams.per22()
    steer = steering.wheel_steer(p.steering, 0.4)
    om = jnp.asarray([40.0, 41.0, 43.0, 44.5])
    vx, vy, r = 9.0, 0.3, 0.5
    ones = jnp.ones(4)
    _, (alpha, slip) = D._wheel_forces(
        p, jnp.full(4, 700.0), steer, 0.0, vx * ones, vy * ones, r * ones, om
    )
    ref = kinematics.wheel_slip(p.geometry, vx, vy, r, steer, om, p.r_eff)
    np.testing.assert_allclose(alpha, ref.alpha, rtol=1e-12)
    np.testing.assert_allclose(slip, ref.slip, rtol=1e-12)


# --- straight line ----------------------------------------------------------------------------


def test_standstill_launch_straight_and_stable():
    p = D.PlantParams.per22()
    n = 270  # 4.05 s
    sf, out = SIM(p, D.PlantState.at_rest(), constant_inputs(n, torque=25.0), DT)
    for leaf in jax.tree_util.tree_leaves((sf, out)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # zero steer, symmetric torque: no yaw and no lateral motion (mirror-symmetric toe-out)
    assert abs(float(sf.r)) < 1e-6 and abs(float(sf.vy)) < 1e-6
    assert abs(float(sf.y)) < 1e-5 and abs(float(sf.psi)) < 1e-6
    # launch acceleration, closed form: a = (Σ T·g_r·η_gb/R − c_rr·m·g)/(m + ΣJ_w/R²)
    # (TVS_SPEC 1 constants; quasi-static wheel, drag < 0.3 % below 3 m/s)
    r_eff, gear = 0.2228169, np.array([6.63043, 6.63043, 7.95652, 7.95652])
    force = np.sum(25.0 * gear * 0.97 / r_eff) - 0.015 * 296 * 9.81
    a_ref = force / (296 + 4 * 0.25 / r_eff**2)
    vx_series = np.asarray(
        SIM(p, D.PlantState.at_rest(), constant_inputs(20, torque=25.0), DT)[0].vx
    )
    assert vx_series / (20 * DT) == pytest.approx(a_ref, rel=0.01)
    # no oscillation: wheel speeds rise monotonically, slip ratios stay positive and bounded,
    # and the longitudinal forces never reverse
    om = np.asarray(out.omega_m)
    assert np.all(np.diff(om, axis=0) >= -1e-3)
    s = np.asarray(out.slip)
    assert np.all(s > 0) and np.all(s < 0.1)
    assert np.all(np.asarray(out.fx) > 0)
    # top speed region: power and RPM limits cut the rear motors (TVS_SPEC 7)
    assert float(sf.vx) > 25.0


def test_motor_lag_exact_first_order():
    tau = 0.02
    p = D.PlantParams.per22(tau_motor=tau)
    _, out = SIM(p, D.PlantState.at_rest(), constant_inputs(3, torque=20.0), DT)
    t = DT * np.arange(1, 4)
    np.testing.assert_allclose(out.motor_torque[:, 0], 20 * (1 - np.exp(-t / tau)), rtol=1e-5)


def test_braking_closed_form_and_fade():
    p = D.PlantParams.per22()
    pb = 3.0  # MPa
    sf, out = SIM(p, D.PlantState.initial(20.0), constant_inputs(20, brake=pb), DT)
    # deceleration from the brake torques (TVS_SPEC 5), quasi-static wheels, with drag and
    # rolling resistance at the mean speed: a = −(Σc·P_b/R + D + c_rr·m·g)/(m + ΣJ_w/R²)
    r_eff = 0.2228169
    v_mean = 0.5 * (20.0 + float(sf.vx))
    resist = 0.5 * 1.225 * 1.174 * v_mean**2 + 0.015 * 296 * 9.81
    a_ref = -(pb * 2 * (61.3278 + 40.5366) / r_eff + resist) / (296 + 4 * 0.25 / r_eff**2)
    assert (float(sf.vx) - 20.0) / (20 * DT) == pytest.approx(a_ref, rel=0.01)
    # at rest the brakes do nothing (fade below ω_off − w/2 = 2.5 rad/s) and nothing moves
    s0, out0 = SIM(p, D.PlantState.at_rest(), constant_inputs(20, brake=pb), DT)
    assert float(jnp.max(jnp.abs(s0.omega))) == 0.0 and float(s0.vx) == 0.0
    assert float(jnp.max(jnp.abs(out0.brake_torque))) == 0.0
    f = np.asarray(D.brake_fade(p, jnp.asarray([-10.0, -5.0, 0.0, 2.5, 5.0, 7.5, 10.0])))
    np.testing.assert_allclose(f, [-1.0, -0.5, 0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-7)


# --- cornering --------------------------------------------------------------------------------


def _closed_form_yaw_gain(p: D.PlantParams, v: float) -> float:
    """Steady-state yaw-rate gain r/θ_avg = V/(L + K·V²) of the linear single-track model.

    K = (m/L)(l_r/C_f − l_f/C_r) with the axle cornering stiffness C = 2·R'(0)·C(F_z) per axle
    (the tire's origin stiffness is R'(0)·C, TVS_SPEC 4) at the steady-speed axle loads: weight,
    downforce and the pitch transfer h·D/L of the drag that the drive force balances.
    """
    g = p.geometry
    lf, lr, wb = float(g.lf), float(g.lr), float(g.lf + g.lr)
    # at constant speed m·a_x = 0 and `wheel_loads` adds the drag pitch transfer h·D/(2L)
    fz = np.asarray(D.wheel_loads(p, v, 0.0, 0.0))
    a, b, c, d = np.asarray(p.tire.r_coef)
    r0 = a * b + c * d
    cf = 2 * r0 * float(tire.cornering_stiffness(p.tire, fz[0]))
    cr = 2 * r0 * float(tire.cornering_stiffness(p.tire, fz[2]))
    k = 296.0 / wb * (lr / cf - lf / cr)
    return v / (wb + k * v * v), k


@pytest.mark.parametrize("front_heavy", [False, True])
def test_linear_yaw_gain_matches_single_track(x64, front_heavy):
    geo = kinematics.Geometry(lf=0.60, lr=0.9751) if front_heavy else kinematics.Geometry()
    p = D.PlantParams.per22(geometry=geo)
    speeds = jnp.asarray([10.0, 20.0])
    ay_target = 1.0  # m/s², deep in the linear range
    sw = []
    for v in np.asarray(speeds):
        theta = 1.575 * ay_target / v**2  # rad at the wheels, neutral-steer estimate
        sw.append(math.radians(math.degrees(theta) / 0.6536 / (0.00962 * 25.4)))
    run = jax.jit(jax.vmap(lambda v, s: speed_hold_run(p, v, s, 200), in_axes=(0, 0)))
    sf, (st, out) = run(speeds, jnp.asarray(sw))
    for i, v in enumerate(np.asarray(speeds)):
        tl, tr = steering.tire_angles(p.steering, sw[i])
        theta_avg = 0.5 * float(tl + tr)
        gain = float(sf.r[i]) / theta_avg
        ref, k = _closed_form_yaw_gain(p, float(sf.vx[i]))
        assert gain == pytest.approx(ref, rel=0.02), (v, gain, ref, k)
        # steady: yaw rate settled over the last 0.5 s
        assert float(jnp.ptp(st.r[i, -33:])) < 1e-3 * abs(float(sf.r[i]))
    if front_heavy:  # the variant is clearly understeering: K·V² ≈ 10 % of L at 20 m/s
        assert _closed_form_yaw_gain(p, 20.0)[1] * 400 > 0.1 * 1.575 * 0.8


def test_mirror_symmetry(x64):
    p = D.PlantParams.per22(mu_road=jnp.asarray([0.6, 0.5, 0.7, 0.65]))
    pm = eqx.tree_at(lambda q: q.mu_road, p, p.mu_road[jnp.asarray([1, 0, 3, 2])])
    n = 120
    t = DT * jnp.arange(n)
    steer = 0.8 * jnp.sin(2 * math.pi * 0.8 * t)
    torque = jnp.stack([8 + 0 * t, 14 + 0 * t, 10 + 2 * jnp.sin(t), 18 + 0 * t], axis=1)
    u = D.PlantInput(steer=steer, torque=torque, brake=jnp.where(t > 1.2, 1.0, 0.0))
    swap = jnp.asarray([1, 0, 3, 2])
    um = D.PlantInput(steer=-steer, torque=torque[:, swap], brake=u.brake)
    s0 = D.PlantState.initial(12.0)
    a, oa = SIM(p, s0, u, DT)
    b, ob = SIM(pm, s0, um, DT)
    tol = dict(rtol=1e-9, atol=1e-9)
    for name in ("x", "vx", "e_batt", "e_slip"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), **tol)
    for name in ("y", "psi", "vy", "r", "ay"):
        np.testing.assert_allclose(getattr(a, name), -getattr(b, name), **tol)
    np.testing.assert_allclose(a.omega, b.omega[swap], **tol)
    np.testing.assert_allclose(oa.fy, -ob.fy[:, swap], **tol)
    assert abs(float(a.psi)) > 0.01  # the manoeuvre really turns


# --- energy -----------------------------------------------------------------------------------


def test_energy_bookkeeping(x64):
    # launch, turn with torque vectoring, regenerate, brake hard on split-μ
    p = D.PlantParams.per22(mu_road=jnp.asarray([2 / 3, 0.3, 2 / 3, 0.3]), tau_motor=0.01)
    n = 400
    t = DT * np.arange(n)
    steer = np.where((t > 1.5) & (t < 3.0), 0.6 * np.sin(math.pi * (t - 1.5) / 1.5), 0.0)
    tq = np.where(t[:, None] < 3.0, [20.0, 24.0, 22.0, 25.0], 0.0)
    tq = np.where((t[:, None] >= 3.0) & (t[:, None] < 4.5), -15.0, tq)
    brake = np.where(t >= 4.5, 2.5, 0.0)
    u = D.PlantInput(steer=jnp.asarray(steer), torque=jnp.asarray(tq), brake=jnp.asarray(brake))
    sf, out = SIM(p, D.PlantState.at_rest(), u, DT)
    ke = float(D.kinetic_energy(p, sf))
    losses = {k: float(getattr(sf, k)) for k in ("e_slip", "e_aero", "e_rr", "e_brake", "e_gb")}
    losses["e_motor"] = float(sf.e_motor)
    gross = float(np.sum(np.abs(np.asarray(out.p_batt))) * DT)
    # battery energy = kinetic (body + yaw + wheel spin) + all losses, to 0.1 % of throughput
    resid = float(sf.e_batt) - ke - sum(losses.values())
    assert abs(resid) < 1e-3 * gross, (resid, gross, losses)
    for k, v in losses.items():
        assert v > 0, k
    for name in ("p_slip", "p_aero", "p_rr", "p_brake", "p_gb", "p_motor"):
        assert float(jnp.min(getattr(out, name))) > -1e-6 * gross, name
    assert float(jnp.min(out.p_batt)) < 0  # regeneration did charge the battery


# --- convergence ------------------------------------------------------------------------------


def _kpis(p):
    launch, _ = SIM(p, D.PlantState.at_rest(), constant_inputs(267, torque=25.0), DT)
    turn, (st, _) = jax.jit(lambda q: speed_hold_run(q, 15.0, math.radians(40), 200))(p)
    return {
        "launch_v4s": float(launch.vx),
        "launch_x4s": float(launch.x),
        "turn_r": float(turn.r),
        "turn_ay": float(turn.ay),
    }


def test_halving_the_step_changes_kpis_below_one_percent(x64):
    coarse = _kpis(D.PlantParams.per22(n_substeps=6))
    fine = _kpis(D.PlantParams.per22(n_substeps=12))
    for k in coarse:
        rel = abs(coarse[k] - fine[k]) / abs(fine[k])
        assert rel < 0.01, (k, coarse[k], fine[k])
        assert rel < 1e-3, (k, rel)  # measured: < 1e-4


@pytest.mark.slow
def test_halving_the_step_near_the_limit(x64):
    # 60° step steer at 20 m/s (near the limit, β ≈ 6°): the most step-sensitive case measured
    def peak(p):
        def body(st, k):
            sw = jnp.where(k * DT >= 0.2, math.radians(60.0), 0.0)
            tq = jnp.clip(20 * (20 - st.vx) + 4, -25, 25)
            st, _ = D.step(p, st, D.PlantInput(sw, jnp.full(4, tq), 0.0), DT)
            return st, st

        _, st = jax.lax.scan(body, D.PlantState.initial(20.0), jnp.arange(150))
        return float(jnp.max(st.r)), float(jnp.max(jnp.abs(st.vy)))

    a = peak(D.PlantParams.per22(n_substeps=6))
    b = peak(D.PlantParams.per22(n_substeps=12))
    for x, y in zip(a, b, strict=True):
        assert abs(x - y) / abs(y) < 0.005


# --- numerics ---------------------------------------------------------------------------------


def test_low_speed_spin_is_stable(x64):
    p = D.PlantParams.per22()
    # a car sliding sideways and spinning at walking speed, brakes on: stiff lateral modes
    s0 = D.PlantState.initial(2.0, p, vy0=1.5, r0=2.0)
    sf, out = SIM(p, s0, constant_inputs(200, steer=0.3, brake=3.0), DT)
    for leaf in jax.tree_util.tree_leaves((sf, out)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert abs(float(sf.vy)) < 0.05 and abs(float(sf.r)) < 0.05


GRAD_STEPS = 60


def _grad_setup():
    p = D.PlantParams.per22(n_substeps=2)
    t = DT * jnp.arange(GRAD_STEPS)
    u = D.PlantInput(
        steer=0.3 * jnp.sin(2 * math.pi * 0.8 * t),
        torque=jnp.broadcast_to(jnp.asarray([12.0, 14.0, 16.0, 18.0]), (GRAD_STEPS, 4)),
        brake=jnp.where(t > 0.6, 0.5, 0.0),
    )

    def kpi(pp, s0):
        sf, out = D.simulate_open_loop(pp, s0, u, DT)
        return sf.x + 5.0 * sf.y + jnp.mean(jnp.square(out.ay)) + 1e-4 * sf.e_batt

    lift = eqx.tree_at(lambda s: s.ay, D.PlantState.initial(15.0, p), jnp.asarray(40.0))
    assert float(jnp.min(D.wheel_loads(p, 15.0, 0.0, 40.0))) < 0  # inner wheels lifted
    return p, kpi, (D.PlantState.at_rest(), lift, D.PlantState.initial(10.0))


_FD_PARAMS = (("mass", 1e-3), ("cla", 1e-4), ("izz", 1e-3), ("h_cg", 1e-5))


def test_forward_mode_derivatives_finite_and_match_fd(x64):
    """Directional derivatives (forward mode, cheap to compile) w.r.t. four plant parameters at
    once and all tire coefficients, through 60 controller steps: finite at standstill, under
    wheel lift, and equal to central differences on a smooth run."""
    p, kpi, states = _grad_setup()
    names = [n for n, _ in _FD_PARAMS]

    def directional(p, s0, which):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, p)
        tang = eqx.tree_at(lambda q: [getattr(q, k) for k in names], zeros, list(which[:4]))
        tang = eqx.tree_at(lambda q: q.tire, tang, jax.tree_util.tree_map(jnp.ones_like, p.tire))
        tang = eqx.tree_at(
            lambda q: q.tire, tang, jax.tree_util.tree_map(lambda x: x * which[4], tang.tire)
        )
        return jax.jvp(lambda q: kpi(q, s0), (p,), (tang,))

    jvp = jax.jit(directional)
    for s0 in states:
        val, d = jvp(p, s0, jnp.ones(5))
        assert np.isfinite(float(val)) and np.isfinite(float(d))
    f = jax.jit(kpi)
    s0 = states[-1]
    for j, (name, h) in enumerate(_FD_PARAMS):
        base = getattr(p, name)
        fp = float(f(eqx.tree_at(lambda q, k=name: getattr(q, k), p, base + h), s0))
        fm = float(f(eqx.tree_at(lambda q, k=name: getattr(q, k), p, base - h), s0))
        _, d = jvp(p, s0, jnp.zeros(5).at[j].set(1.0))
        assert float(d) == pytest.approx((fp - fm) / (2 * h), rel=1e-4, abs=1e-8), name


@pytest.mark.slow
def test_reverse_mode_gradients_finite_and_match_fd(x64):
    """Reverse mode w.r.t. every plant parameter and the initial state. Slow only because XLA
    compiles the reverse pass of the plant step slowly on CPU (about 1-2 min here)."""
    p, kpi, states = _grad_setup()
    grad = jax.jit(jax.value_and_grad(kpi, argnums=(0, 1)))
    for s0 in states:
        val, g = grad(p, s0)
        assert np.isfinite(float(val))
        for leaf in jax.tree_util.tree_leaves(g):
            assert np.all(np.isfinite(np.asarray(leaf)))
    f = jax.jit(kpi)
    s0 = states[-1]
    for name, h in _FD_PARAMS:
        base = getattr(p, name)
        fp = float(f(eqx.tree_at(lambda q, k=name: getattr(q, k), p, base + h), s0))
        fm = float(f(eqx.tree_at(lambda q, k=name: getattr(q, k), p, base - h), s0))
        assert float(getattr(g[0], name)) == pytest.approx((fp - fm) / (2 * h), rel=1e-4), name


def test_numpy_plant_parity():
    # experiments/numpy_plant.py (same equations; forward-difference Jacobian) vs the JAX step
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "numpy_plant.py"
    spec = importlib.util.spec_from_file_location("numpy_plant", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    worst = mod.parity_check(n_steps=8, n=3)
    assert max(worst.values()) < 1e-6, worst


# --- step structure: integrators as objects ---------------------------------------------------


def test_integrators_are_objects_and_config_names_map():
    from tvsjax._errors import UserError

    assert isinstance(D.PlantParams.per22().integrator, D.Ros2)
    euler = D.PlantParams.per22(integrator="euler").integrator
    assert isinstance(euler, D.LinearlyImplicitEuler) and euler.name == "euler"
    # an instance and its configuration name give the same (static, hashable) parameters
    a, b = D.PlantParams.per22(integrator=D.Ros2()), D.PlantParams.per22(integrator="ros2")
    assert a.integrator == b.integrator and hash(a.integrator) == hash(b.integrator)
    assert D.Ros2(frozen_jacobian=True) != D.Ros2()
    assert set(D.INTEGRATORS) == {"ros2", "euler"}
    with pytest.raises(UserError, match="PlantParams.integrator"):
        D.PlantParams.per22(integrator="rk4")


def test_euler_is_first_order_close_to_ros2():
    # the same 20-step launch as in test_standstill_launch_straight_and_stable: the linearly
    # implicit Euler scheme (first order) lands within 1 % of ROS2's speed
    u = constant_inputs(20, torque=25.0)
    ros2 = SIM(D.PlantParams.per22(), D.PlantState.at_rest(), u, DT)[0]
    euler = SIM(D.PlantParams.per22(integrator="euler"), D.PlantState.at_rest(), u, DT)[0]
    assert float(euler.vx) == pytest.approx(float(ros2.vx), rel=0.01)
    assert float(euler.vx) != float(ros2.vx)


def test_tangent_kinematics_equal_tan_of_the_slip_angle():
    """The substep gives the tire tan α = −v_lat/|v_long| (`_tan_slip4`) instead of
    α = −arctan2(v_lat, |v_long|) (`_kinematics4`, the sensors' α); closed form:
    tan(−arctan2(y, x)) = −y/x for x > 0, the regularised denominator being >= v_reg/2 > 0.
    Random states incl. standstill, reversing and large steer; float32 rounding only."""
    p = D.PlantParams.per22()
    rng = np.random.default_rng(3)
    for _ in range(20):
        vx, vy, r = rng.uniform(-3, 30), rng.uniform(-3, 3), rng.uniform(-2, 2)
        if rng.random() < 0.3:
            vx, vy, r = 1e-4 * vx, 1e-4 * vy, 1e-3 * r  # near standstill
        om = jnp.asarray(rng.uniform(-5, 100, 4), jnp.float32)
        ang = D.WheelAngles.of(jnp.asarray(rng.uniform(-0.5, 0.5, 4), jnp.float32))
        ones = jnp.ones(4, jnp.float32)
        args = (p, ang, vx * ones, vy * ones, r * ones, om)
        alpha, slip = D._kinematics4(*args)
        tan_a, slip2 = D._tan_slip4(*args)
        np.testing.assert_array_equal(slip, slip2)
        # compared as angles (well conditioned also where |α| nears π/2): a few float32 ulps
        # of π/2 (1.2e-7 each)
        np.testing.assert_allclose(np.arctan(np.asarray(tan_a, np.float64)), alpha, rtol=0,
                                   atol=5e-7)
