"""Seed 001 criteria against closed-form or constructed references.

References: a linear single-track car (known axle stiffnesses, integrated here with the exact
matrix exponential) for cornering stiffness and understeer gradient, K = (m/L)(l_r/C_f −
l_f/C_r); steady-state single-track relations for the constant-radius and constant-steer
methods; first- and second-order yaw responses with textbook rise/peak/overshoot formulas; a
Pacejka magic-formula slip curve with its analytic peak; a braking run with a known
deceleration plateau; a sine-with-dwell input through a first-order yaw response.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from tvsjax import manoeuvres as man
from tvsjax.criteria import Car, Log, criteria_of, evaluate, pad
from tvsjax.criteria import metrics as M

# linear single-track car (seed 3.2), made-up but car-like numbers
MASS, IZZ, LF, LR = 300.0, 200.0, 0.8, 0.75
CF, CR = 40000.0, 52000.0
WB = LF + LR
K_CLOSED = MASS / WB * (LR / CF - LF / CR)  # rad/(m/s^2), > 0 understeer
CAR = Car(
    mass=jnp.asarray(MASS),
    lf=jnp.asarray(LF),
    lr=jnp.asarray(LR),
    izz=jnp.asarray(IZZ),
    steer_ratio=jnp.asarray(0.16),
)


def bicycle(t, delta, v):
    """Linear single track at constant speed v: states (v_y, r), exact zero-order-hold
    discretisation. Returns a `Log` with axle quantities split equally over the wheels."""
    a = np.array(
        [
            [-(CF + CR) / (MASS * v), -(LF * CF - LR * CR) / (MASS * v) - v],
            [-(LF * CF - LR * CR) / (IZZ * v), -(LF**2 * CF + LR**2 * CR) / (IZZ * v)],
        ]
    )
    b = np.array([CF / MASS, LF * CF / IZZ])
    dt = t[1] - t[0]
    e = scipy.linalg.expm(np.block([[a, b[:, None]], [np.zeros((1, 3))]]) * dt)
    ad, bd = e[:2, :2], e[:2, 2]
    x = np.zeros(2)
    xs = []
    for d in delta:
        xs.append(x)
        x = ad @ x + bd * d
    vy, r = np.array(xs).T
    af = delta - (vy + LF * r) / v
    ar = -(vy - LR * r) / v
    fyf, fyr = CF * af, CR * ar
    ay = (fyf + fyr) / MASS
    fz = np.array([MASS * 9.81 * LR / WB / 2] * 2 + [MASS * 9.81 * LF / WB / 2] * 2)
    n = len(t)
    return Log(
        t=jnp.asarray(t),
        valid=jnp.ones(n),
        steer_wheel=jnp.asarray(delta / 0.16),
        vx=jnp.full(n, v),
        vy=jnp.asarray(vy),
        r=jnp.asarray(r),
        ax=jnp.zeros(n),
        ay=jnp.asarray(ay),
        delta=jnp.asarray(delta),
        alpha=jnp.asarray(np.stack([af, af, ar, ar], -1)),
        fy=jnp.asarray(np.stack([fyf / 2, fyf / 2, fyr / 2, fyr / 2], -1)),
        fz=jnp.asarray(np.broadcast_to(fz, (n, 4)).copy()),
    )


@pytest.fixture(scope="module")
def ramp_log():
    t = np.arange(0.0, 12.0, 0.005)
    delta = np.clip(t - 1.0, 0.0, None) * 0.006  # 0.34 deg/s road wheel: quasi-steady
    return bicycle(t, delta, 15.0)


def test_cornering_stiffness_of_linear_single_track(ramp_log):
    c = evaluate(ramp_log, "ramp_steer", CAR)["cornering_stiffness"]
    np.testing.assert_allclose(c["C_front"], CF, rtol=1e-3)
    np.testing.assert_allclose(c["C_rear"], CR, rtol=1e-3)
    np.testing.assert_allclose(c["Cn_front"], CF / (MASS * 9.81 * LR / WB), rtol=1e-3)
    assert c["n_linear"] > 100


def test_cornering_stiffness_from_accelerations(ramp_log):
    # no force/slip channels: axle forces from a_y and dr/dt, slip angles from v_y (seed 3.2)
    log = Log(
        t=ramp_log.t,
        valid=ramp_log.valid,
        steer_wheel=ramp_log.steer_wheel,
        vx=ramp_log.vx,
        vy=ramp_log.vy,
        r=ramp_log.r,
        ax=ramp_log.ax,
        ay=ramp_log.ay,
        delta=ramp_log.delta,
    )
    c = evaluate(log, "ramp_steer", CAR)["cornering_stiffness"]
    np.testing.assert_allclose(c["C_front"], CF, rtol=2e-3)
    np.testing.assert_allclose(c["C_rear"], CR, rtol=2e-3)


def test_understeer_gradient_matches_closed_form(ramp_log):
    k = evaluate(ramp_log, "ramp_steer", CAR)["understeer_gradient"]
    np.testing.assert_allclose(k["K"], K_CLOSED, rtol=2e-2)
    np.testing.assert_allclose(k["K_deg_per_g"], math.degrees(K_CLOSED) * 9.81, rtol=2e-2)


def test_understeer_gradient_mirror_symmetric(ramp_log):
    mirror = jax.tree.map(lambda a: a, ramp_log)
    neg = ("steer_wheel", "vy", "r", "ay", "delta", "alpha", "fy")
    mirror = Log(
        **{
            f: (-getattr(ramp_log, f) if f in neg else getattr(ramp_log, f))
            for f in Log.__dataclass_fields__
        }
    )
    a = evaluate(ramp_log, "ramp_steer", CAR)
    b = evaluate(mirror, "ramp_steer", CAR)
    for crit in a:
        for key in a[crit]:
            np.testing.assert_allclose(b[crit][key], a[crit][key], rtol=1e-4, atol=1e-6)


def _steady_log(v, delta, radius=None):
    """Steady-state single-track samples: δ = L/R + K a_y with a_y = V²/R, r = V/R."""
    if radius is None:  # constant steer: R = (L + K V²)/δ
        radius = (WB + K_CLOSED * v**2) / delta
    else:
        delta = WB / radius + K_CLOSED * v**2 / radius
    n = len(v)
    r = v / radius
    return Log(
        t=jnp.arange(n) * 0.1,
        valid=jnp.ones(n),
        steer_wheel=jnp.asarray(delta / 0.16),
        vx=jnp.asarray(v),
        r=jnp.asarray(r),
        ay=jnp.asarray(v * r),
        ax=jnp.zeros(n),
        delta=jnp.asarray(delta * np.ones(n)),
    )


def test_understeer_constant_radius_and_constant_steer_methods():
    v = np.linspace(3.0, 10.0, 200)
    cr = jax.jit(M.understeer_constant_radius)(**_args(_steady_log(v, None, radius=40.0)))
    np.testing.assert_allclose(cr["K"], K_CLOSED, rtol=1e-4)
    np.testing.assert_allclose(cr["radius_fit"], 40.0, rtol=1e-4)
    log = _steady_log(v, 0.08)
    cs = jax.jit(M.understeer_constant_steer)(log.r, log.vx, log.ay, WB, log.valid, log.delta)
    np.testing.assert_allclose(cs["K"], K_CLOSED, rtol=1e-3)
    # the general estimator agrees with both
    g = jax.jit(M.understeer_gradient)(log.delta, log.r, log.vx, log.ay, WB, log.valid)
    np.testing.assert_allclose(g["K"], K_CLOSED, rtol=1e-3)


def _args(log):
    return dict(delta=log.delta, ay=log.ay, v=log.vx, wheelbase=WB, valid=log.valid)


def test_step_response_first_order():
    # steering ramp over ts, first-order yaw response r' = (G δ - r)/tau (closed form below)
    dt, t0, ts, tau, gain, d0 = 1e-3, 1.0, 0.1, 0.08, 0.4, 0.5
    t = np.arange(0.0, 4.0, dt)
    steer = d0 * np.clip((t - t0) / ts, 0.0, 1.0)

    def r_of(tt):
        u = np.clip(tt - t0, 0.0, None)
        ramp = np.where(
            u < ts,
            u - tau * (1 - np.exp(-u / tau)),
            ts - tau * np.exp(-u / tau) * (np.exp(np.minimum(u, ts) / tau) - 1),
        )
        return gain * d0 / ts * ramp

    r = r_of(t)
    t90 = scipy.optimize.brentq(lambda x: r_of(x) - 0.9 * gain * d0, t0, t0 + 2.0)
    res = jax.jit(M.step_response)(
        jnp.asarray(t), jnp.asarray(steer), jnp.asarray(r), jnp.ones(t.size)
    )
    np.testing.assert_allclose(res["t_steer50"], t0 + ts / 2, atol=dt / 10)
    np.testing.assert_allclose(res["T_90"], t90 - (t0 + ts / 2), atol=2e-4)
    np.testing.assert_allclose(res["gain"], gain, rtol=1e-4)
    assert abs(float(res["overshoot"])) < 1e-4
    assert float(res["found"]) == 1


def test_step_response_second_order_peak_and_overshoot():
    dt, t0, zeta, wn, gain, d0 = 1e-3, 1.0, 0.4, 12.0, 0.35, -0.3  # left turn
    t = np.arange(0.0, 5.0, dt)
    steer = np.where(t >= t0 - 1e-12, d0, 0.0)
    wd = wn * math.sqrt(1 - zeta**2)
    u = np.clip(t - t0, 0.0, None)
    r = (
        gain
        * d0
        * (1 - np.exp(-zeta * wn * u) * (np.cos(wd * u) + zeta * wn / wd * np.sin(wd * u)))
    )
    res = jax.jit(M.step_response)(
        jnp.asarray(t), jnp.asarray(steer), jnp.asarray(r), jnp.ones(t.size)
    )
    np.testing.assert_allclose(
        res["overshoot"], math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), atol=1e-3
    )
    # the 50 % crossing of an ideal step lies half a sample before it (linear interpolation)
    np.testing.assert_allclose(res["T_peak"], math.pi / wd + dt / 2, atol=1.5 * dt)
    np.testing.assert_allclose(res["gain"], gain, rtol=1e-4)


def test_responsiveness_is_slope_of_yaw_rate_on_steer():
    t = np.arange(0.0, 3.0, 0.01)
    delta = np.interp(t, [0, 1.0, 1.2, 1.4], [0, 0, 0.075, 0.0])  # 90 deg SWA impulse, 0.2 s
    r = 0.7 * delta + 0.01  # plus an offset: the slope must ignore it
    res = jax.jit(M.responsiveness)(
        jnp.asarray(t), jnp.asarray(delta), jnp.asarray(r), jnp.ones(t.size)
    )
    np.testing.assert_allclose(res["responsiveness"], 0.7, rtol=1e-4)
    np.testing.assert_allclose(res["t_event"], 1.0 + 0.05 * 0.2, atol=1e-3)  # 5 % of the peak


_SLIP = jax.jit(M.slip_curve, static_argnames="n_bins")


def test_slip_curve_peak_and_stability_of_magic_formula():
    b, c, d = 10.0, 1.9, 3000.0
    mf = lambda a: d * np.sin(c * np.arctan(b * a))
    alpha = np.linspace(0.0, 0.3, 20000)
    a_pk = math.tan(math.pi / (2 * c)) / b  # dF/dα = 0
    res = _SLIP(jnp.asarray(alpha), jnp.asarray(mf(alpha)), jnp.ones(alpha.size), n_bins=300)
    np.testing.assert_allclose(res["F_peak"], d, rtol=1e-4)
    np.testing.assert_allclose(res["alpha_peak"], a_pk, atol=0.3 / 300)
    np.testing.assert_allclose(res["stability_lo"], mf(0.9 * a_pk) / d, atol=2e-3)
    np.testing.assert_allclose(res["stability_hi"], mf(1.1 * a_pk) / d, atol=2e-3)
    assert float(res["peak_inside"]) == 1
    # the same curve mirrored (left turn) gives the same numbers
    neg = _SLIP(jnp.asarray(-alpha), jnp.asarray(-mf(alpha)), jnp.ones(alpha.size), n_bins=300)
    np.testing.assert_allclose(neg["F_peak"], res["F_peak"], rtol=1e-6)


def _braking_log(a_b=9.0, v0=19.4, tb=1.0):
    t = np.arange(0.0, 5.0, 0.01)
    decel = a_b * np.clip((t - tb) / 0.1, 0.0, 1.0)
    v = np.maximum(v0 - np.cumsum(decel) * 0.01, 0.0)
    ax = np.where(v > 0, -decel, 0.0)
    n = t.size
    return Log(
        t=jnp.asarray(t),
        valid=jnp.ones(n),
        steer_wheel=jnp.zeros(n),
        vx=jnp.asarray(v),
        r=jnp.zeros(n),
        ax=jnp.asarray(ax),
        ay=jnp.zeros(n),
    )


def test_friction_from_braking_plateau():
    # seed 5.9: mean deceleration 9.0068 m/s^2 gives mu = 0.92; here a plateau of 9.0
    res = evaluate(_braking_log(9.0), "braking", CAR)["friction"]
    np.testing.assert_allclose(res["mu"], 9.0 / 9.81, rtol=1e-5)
    assert res["found"] == 1


def test_split_mu_statistics_of_constructed_run():
    log = _braking_log(6.0)
    t = np.asarray(log.t)
    steer = np.where(t >= 1.0, 0.3 * np.sin(2 * np.pi * (t - 1.0)), 0.0)
    r = np.where(t >= 1.0, 0.2 * np.sin(np.pi * (t - 1.0)), 0.0)
    log = Log(
        t=log.t,
        valid=log.valid,
        steer_wheel=jnp.asarray(steer),
        vx=log.vx,
        r=jnp.asarray(r),
        ax=log.ax,
        ay=log.ay,
    )
    res = evaluate(log, "split_mu_braking", CAR)["split_mu"]
    # onset: deceleration through 0.2 g on the 0.1 s ramp; stop: speed 0.5 m/s, reached
    # (v0 - 0.5)/a after the ramp's mean delay of 0.05 s
    t_on = 1.0 + 0.1 * 0.2 * 9.81 / 6.0
    t_end = 1.0 + 0.05 + (19.4 - 0.5) / 6.0
    np.testing.assert_allclose(res["t_stop"], t_end - t_on, atol=0.01)
    np.testing.assert_allclose(res["swa_max"], 0.3, atol=1e-3)
    np.testing.assert_allclose(res["swa_range"], 0.6, atol=2e-3)
    np.testing.assert_allclose(res["r_max"], 0.2, atol=1e-3)
    heading = 0.2 / np.pi * (1 - np.cos(np.pi * (t_end - 1.0)))
    np.testing.assert_allclose(res["heading_change"], heading, atol=2e-3)


def test_sine_with_dwell_ratios_first_order_yaw():
    m = man.sine_with_dwell(20.0, steer_deg=80.0, t_start=1.0, duration=6.0)
    dt, tau, g = 0.005, 0.25, 0.05
    t = np.arange(0.0, 6.0, dt)
    sw = np.asarray(man.steer_at(m, jnp.asarray(t)))
    r = np.zeros_like(t)
    for k in range(1, t.size):  # exact first-order hold response
        e = math.exp(-dt / tau)
        r[k] = e * r[k - 1] + (1 - e) * g * sw[k - 1]
    log = Log(
        t=jnp.asarray(t),
        valid=jnp.ones(t.size),
        steer_wheel=jnp.asarray(sw),
        vx=jnp.full(t.size, 20.0),
        vy=jnp.zeros(t.size),
        r=jnp.asarray(r),
    )
    res = jax.jit(M.sine_with_dwell)(log.t, log.steer_wheel, log.r, log.vx, log.vy, log.valid)
    # completion of steer: the builder's last knot (the profile returns to zero there)
    t_cos = float(m.steer_t[2 * ((man.N_STEER - 6) // 2) - 1])
    np.testing.assert_allclose(res["t_cos"], t_cos, atol=dt)
    r_pk = np.max(-r[(t >= 1.0 + 1 / 1.4) & (t <= t_cos)])
    r_cos = np.interp(t_cos, t, r)
    np.testing.assert_allclose(res["r_peak"], r_pk, rtol=1e-3)
    for key, lag in (("ratio_1_00", 1.0), ("ratio_1_75", 1.75)):
        np.testing.assert_allclose(res[key], -r_cos * math.exp(-lag / tau) / r_pk, atol=2e-3)


def test_lateral_displacement_straight_with_sideslip():
    t = np.arange(0.0, 3.0, 0.01)
    n = t.size
    y = jax.jit(M.lateral_position)(
        jnp.asarray(t), jnp.full(n, 20.0), jnp.full(n, 0.5), jnp.zeros(n), jnp.ones(n)
    )
    np.testing.assert_allclose(np.asarray(y), 0.5 * t, atol=1e-5)


def test_batched_criteria_equal_single_runs(ramp_log):
    short = jax.tree.map(lambda a: a[:1500], ramp_log)
    batch = pad([ramp_log, short])
    f = jax.jit(lambda lg: criteria_of(lg, "ramp_steer", CAR))
    out = jax.vmap(f)(batch)
    one = f(short)
    for crit in one:
        for key in one[crit]:
            np.testing.assert_allclose(out[crit][key][1], one[crit][key], rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_per22_passive_ramp_steer_against_tire_model_closed_form():
    """The PER22 plant without torque vectoring (equal split): axle stiffness from the trace
    against 2·R'(0)·C(F_z,static) of the tire model (TVS_SPEC 4), and K against the closed form
    with those stiffnesses (load transfer and aero make both approximate: 8 %, 0.3 deg/g)."""
    import sys

    sys.path.insert(0, "experiments")
    from seed001_programme import closed_form_K

    from tvsjax import criteria as C
    from tvsjax import simulate as sim
    from tvsjax.controller import Allocation

    m = man.ramp_steer(15.0, rate_deg_s=20.0, t_start=1.0, duration=6.0)
    res = sim.simulate_batch(
        sim.stack_scenarios([sim.Scenario.default(m)]),
        sim.SimConfig(duration=6.0, allocation=Allocation.EQUAL),
    )
    tr = jax.tree.map(lambda a: np.asarray(a[0]), res.trace)
    out = C.evaluate(C.from_trace(tr), "ramp_steer", C.Car.from_plant(), t_event=1.0)
    ref = closed_form_K()
    cs = out["cornering_stiffness"]
    np.testing.assert_allclose(cs["C_front"], ref["C_front"], rtol=0.08)
    np.testing.assert_allclose(cs["C_rear"], ref["C_rear"], rtol=0.08)
    np.testing.assert_allclose(
        out["understeer_gradient"]["K_deg_per_g"], ref["K_deg_per_g"], atol=0.3
    )
