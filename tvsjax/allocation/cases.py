"""Random and sequential allocation problems for tests and the allocator report (issue 3).

Physically plausible controller quantities for the PER22 car (TVS_SPEC 1 constants, section 7
arms and bounds), drawn per category so that every regime the allocator must handle appears:
nominal driving, regen, low-speed bounds (lb := 0.001, no regen below 85 rad/s), standstill
(zero power row), degenerate symmetric problems (non-unique LP optimum), unreachable yaw targets,
bound conflicts (lb > ub), unreachable power intervals and zero-crossing torques.
Host-side NumPy; returns the keyword arguments of `allocator.build_problem` with a leading axis.
"""

from __future__ import annotations

import numpy as np

L_F, L_R = 0.7922471, 0.7828529
S_F, S_R = 0.647895, 0.62102
R_EFF = 0.2228169
GR = np.array([6.63043, 6.63043, 7.95652, 7.95652])
C_T2F = np.array([29.0, 29.0, 35.0, 35.0])
ETA_M = 0.85
J = 75.0
P_MOTOR = 15000.0
P_BATT, P_REGEN = 60e3, 10e3
F_CTRL = 0.015

CATEGORIES = (
    "nominal", "regen", "low_speed", "standstill", "degenerate", "yaw_unreachable",
    "bounds_conflict", "power_unreachable", "zero_crossing",
)


def arms(theta_l, theta_r):
    """Moment arms x_i, y_i (m) of TVS_SPEC 7 for tire angles θ_l, θ_r (rad); shape (..., 4)."""
    cl, sl, cr, sr = np.cos(theta_l), np.sin(theta_l), np.cos(theta_r), np.sin(theta_r)
    one = np.ones_like(theta_l)
    x = np.stack([S_F * cl + L_F * sl, -S_F * cr + L_F * sr, S_R * one, -S_R * one], -1)
    y = np.stack([L_F * cl - S_F * sl, L_F * cr + S_F * sr, -L_R * one, -L_R * one], -1)
    return x, y


def t_rpm(omega_m):
    """RPM torque limit of TVS_SPEC 7, N·m, from motor speed (rad/s)."""
    n = omega_m * 60.0 / (2 * np.pi)
    av, bv, at, bt, ct = 0.2667, -66.353, -0.0987, 45.799, -129.65
    disc = np.maximum(bv * bv - 4 * av * (10452.0 - n), 0.0)
    imax = np.where(n < 7000.0, 70.0, (-bv - np.sqrt(disc)) / (2 * av))
    imax = np.where(n >= 10452.0, 0.0, imax)
    return np.maximum((at * imax**2 + bt * imax + ct) / 100.0, 0.0)


def bounds(omega_m, t_sl, t_prev, tau):
    """lb, ub of TVS_SPEC 7 (N·m) from motor speed, slip limit, previous torque, τ (s)."""
    with np.errstate(divide="ignore"):
        t_pl = np.where(omega_m > 0, P_MOTOR * ETA_M / np.maximum(omega_m, 1e-9), np.inf)
    tau_ = np.asarray(tau)[..., None] * np.ones_like(t_prev)
    dec = np.where(tau_ > 0, np.exp(-F_CTRL / np.where(tau_ > 0, tau_, 1.0)), 0.0)
    t_ml_p = 25 * (1 - dec) + t_prev * dec
    t_ml_m = -25 * (1 - dec) + t_prev * dec
    ub = np.minimum.reduce([t_sl, t_pl, 25 * np.ones_like(t_sl), t_ml_p, t_rpm(omega_m)])
    lb = np.maximum.reduce([-t_sl, -t_pl, -25 * np.ones_like(t_sl), t_ml_m])
    lb = np.where((omega_m < 85.0) & (lb < 0), 0.001, lb)
    return lb, ub


def random_inputs(n: int, seed: int = 0, categories=CATEGORIES) -> dict[str, np.ndarray]:
    """n random problems (build_problem keyword arguments, leading axis n), categories mixed."""
    rng = np.random.default_rng(seed)
    cat = rng.integers(0, len(categories), n)
    names = np.array(categories)[cat]
    is_ = lambda c: names == c
    v = rng.uniform(3.0, 30.0, n)
    v = np.where(is_("low_speed"), rng.uniform(0.0, 3.5, n), v)
    v = np.where(is_("standstill"), 0.0, v)
    steer = rng.uniform(-0.35, 0.35, n)
    steer = np.where(is_("degenerate"), 0.0, steer)
    theta_r = steer * rng.uniform(0.75, 0.95, n)
    theta_l = steer
    r = np.clip(v * steer / (L_F + L_R + 0.24 / 9.81 * v**2), -1.5, 1.5) * rng.uniform(0.5, 1.2, n)
    r = np.where(is_("degenerate"), 0.0, r)
    wv = np.stack([v + S_F * r, v - S_F * r, v + S_R * r, v - S_R * r], -1)
    wv = wv * (1 + 0.03 * rng.standard_normal((n, 4)))
    wv = np.where(is_("degenerate")[:, None], v[:, None], wv)
    omega_m = np.maximum(wv, 0.0) / R_EFF * GR
    t_sl = rng.uniform(3.0, 35.0, (n, 4))
    t_sl = np.where(is_("degenerate")[:, None], 20.0, t_sl)
    t_prev = rng.uniform(-25.0, 25.0, (n, 4))
    zc = is_("zero_crossing")
    t_prev = np.where(zc[:, None], -np.sign(steer)[:, None] * np.array([15, -15, 15, -15]), t_prev)
    tau = np.where(rng.uniform(size=n) < 0.5, 0.0, rng.uniform(0.005, 0.05, n))
    pu = is_("power_unreachable")
    t_prev = np.where(pu[:, None], 25.0, t_prev)
    tau = np.where(pu, 0.1, tau)
    lb, ub = bounds(omega_m, t_sl, t_prev, tau)
    bc = is_("bounds_conflict")
    k = rng.integers(0, 4, n)
    onehot = np.eye(4, dtype=bool)[k] & bc[:, None]
    lo_c = rng.uniform(-5, 5, n)
    lb = np.where(onehot, lo_c[:, None] + 1.0, lb)
    ub = np.where(onehot, lo_c[:, None] - rng.uniform(0.1, 2.0, n)[:, None], ub)
    d = rng.uniform(-1.0, 1.0, n)
    d = np.where(is_("regen"), rng.uniform(-1.0, -0.01, n), d)
    d = np.where(pu, rng.uniform(-1.0, -0.05, n), d)
    d = np.where(is_("nominal") & (rng.uniform(size=n) < 0.3), 1.0, d)
    d = np.where(rng.uniform(size=n) < 0.03, 0.0, d)
    x, y = arms(theta_l, theta_r)
    fy = np.sign(steer)[:, None] * rng.uniform(0, 1500, (n, 4)) + rng.normal(0, 50, (n, 4))
    fy = np.where(is_("degenerate")[:, None], 0.0, fy)
    off = np.sum(y * fy, -1) / J
    af = C_T2F * x / J
    lo_b = np.where(af > 0, af * np.minimum(lb, ub), af * np.maximum(lb, ub)).sum(-1)
    hi_b = np.where(af > 0, af * np.maximum(lb, ub), af * np.minimum(lb, ub)).sum(-1)
    frac = rng.uniform(0.0, 1.0, n)
    frac = np.where(is_("yaw_unreachable"), rng.choice([-0.5, 1.5], n) * rng.uniform(1, 2, n),
                    frac)
    u = off + lo_b + frac * (hi_b - lo_b)
    u = np.where(is_("degenerate"), 0.0, u)
    t_prev = np.clip(t_prev, np.minimum(lb, ub), np.maximum(lb, ub))
    return dict(
        lb=lb, ub=ub, omega_m=omega_m, c_t2f=np.broadcast_to(C_T2F, (n, 4)).copy(), arm_x=x,
        arm_y=y, fy=fy, J=np.full(n, J), u=u, d=d, p_batt=np.full(n, P_BATT),
        p_regen=np.full(n, P_REGEN), eta_m=np.full(n, ETA_M), t_prev=t_prev,
    ), names


def sequence_inputs(n: int = 400, v: float = 6.0, seed: int = 1) -> dict[str, np.ndarray]:
    """A slowly varying sequence (f = 0.015 s steps): slalom steering at constant speed v,
    part throttle, wheel speeds with 0.2 % sensor noise.

    The yaw target, steering and lateral forces vary smoothly; the LP optimum may jump between
    vertices from step to step (PER's chatter at 6 m/s, TVS_SPEC 7).
    """
    rng = np.random.default_rng(seed)
    tt = np.arange(n) * F_CTRL
    steer = 0.25 * np.sin(2 * np.pi * 0.4 * tt)
    r = v * steer / (L_F + L_R + 0.24 / 9.81 * v**2)
    wv = np.stack([v + S_F * r, v - S_F * r, v + S_R * r, v - S_R * r], -1)
    omega_m = wv / R_EFF * GR * (1 + 0.002 * rng.standard_normal((n, 4)))  # sensor noise
    x, y = arms(steer, 0.9 * steer)
    fy = steer[:, None] * 4000.0 * np.array([1.0, 1.0, 0.9, 0.9])
    t_sl = 18.0 + 2.0 * np.sin(2 * np.pi * 0.3 * tt)[:, None] * np.ones(4)
    lb, ub = bounds(omega_m, t_sl, np.zeros((n, 4)), np.zeros(n))
    af = C_T2F * x / J
    off = np.sum(y * fy, -1) / J
    u = off + 0.3 * np.sin(2 * np.pi * 0.4 * tt + 0.5) * (af * ub).__abs__().sum(-1)
    # part throttle: the power limit binds, where front and rear motors deliver almost the same
    # force per watt (C_T2F·η/ω_m: 29/ω_f vs 35/(1.2·ω_f)), so the LP optimum is nearly
    # degenerate and flips between front- and rear-heavy vertices.
    d = 0.25 + 0.05 * np.sin(2 * np.pi * 0.2 * tt)
    return dict(
        lb=lb, ub=ub, omega_m=omega_m, c_t2f=np.broadcast_to(C_T2F, (n, 4)).copy(), arm_x=x,
        arm_y=y, fy=fy, J=np.full(n, J), u=u, d=d, p_batt=np.full(n, P_BATT),
        p_regen=np.full(n, P_REGEN), eta_m=np.full(n, ETA_M), t_prev=np.zeros((n, 4)),
    )
