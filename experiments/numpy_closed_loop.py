"""The whole closed loop in NumPy, vectorised over N scenarios: the fair baseline of the benchmark.

Driver (speed PI, pedal override, steering profile or pure pursuit: `tvsjax.driver`), controller
(yaw reference with its PCHIP limit, PI with anti-windup and tracking, load and tire estimates,
torque bounds, moment arms: `tvsjax.controller`), the differentiable allocator's closed-form
solver (levels 0-2 in closed form, the 33 active-set candidates, Newton refinement:
`tvsjax.allocation.solver`, without the gradient-only parts) and the plant
(`experiments/numpy_plant.py`, ROS2 substeps). Same equations, same order of stages as
`tvsjax.simulate.simulate`, in the SAME dtype as the JAX run (float32 by default), every array
(N, ...) so NumPy's vector loops run over the batch. Not included: the KPIs (0.2 % of the JAX
loop's time in experiments/profile_closed_loop.py) and the trace (only the state is kept).

`parity_check` runs it against `tvsjax.simulate.simulate_batch` in float64 (tests/
test_bench_smoke.py); `run(...)` times it for the benchmark.

    python experiments/numpy_closed_loop.py      # parity and a small timing
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import pathlib
import time

import numpy as np
from scipy.interpolate import PchipInterpolator

HERE = pathlib.Path(__file__).resolve().parent
TORQUE_SCALE, FORCE_SCALE, OMEGA_REGEN_MIN = 25.0, 875.0, 85.0
G = 9.81
V_REG = 0.5


def _load_plant_module():
    spec = importlib.util.spec_from_file_location("numpy_plant", HERE / "numpy_plant.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _patterns():
    free, upper = [], []
    for nfree in (2, 3, 4):
        for fset in itertools.combinations(range(4), nfree):
            rest = [i for i in range(4) if i not in fset]
            for ups in itertools.product((0.0, 1.0), repeat=len(rest)):
                f, u = np.zeros(4), np.zeros(4)
                f[list(fset)] = 1.0
                for i, up in zip(rest, ups, strict=True):
                    u[i] = up
                free.append(f)
                upper.append(u)
    return np.array(free), np.array(upper)


_FREE, _UPPER = _patterns()


def _interp_rows(x, xp, fp):
    """`jnp.interp` per row: x (N,), xp, fp (N, n) (clamped to the end values outside)."""
    n = xp.shape[1]
    i = np.clip(np.sum(xp <= x[:, None], axis=1), 1, n - 1)
    r = np.arange(x.shape[0])
    x0, x1, f0, f1 = xp[r, i - 1], xp[r, i], fp[r, i - 1], fp[r, i]
    dx = x1 - x0
    f = np.where(dx == 0, f1, f0 + (x - x0) / np.where(dx == 0, 1, dx) * (f1 - f0))
    f = np.where(x < xp[:, 0], fp[:, 0], f)
    return np.where(x > xp[:, -1], fp[:, -1], f)


# --- allocator (tvsjax.allocation.solver, batched) ---------------------------------------------


def _solve2(h11, h12, h22, r1, r2):
    det = h11 * h22 - h12 * h12
    tr2 = (h11 + h22) ** 2
    regular = det > 1e-6 * tr2
    sdet = np.where(regular, det, 1.0)
    x1, x2 = (h22 * r1 - h12 * r2) / sdet, (h11 * r2 - h12 * r1) / sdet
    pos = tr2 > 0
    st = np.where(pos, tr2, 1.0)
    y1 = np.where(pos, (h11 * r1 + h12 * r2) / st, 0.0)
    y2 = np.where(pos, (h12 * r1 + h22 * r2) / st, 0.0)
    return np.where(regular, x1, y1), np.where(regular, x2, y2)


def _knapsack_max(a, p, lb, ub, plo, phi, rtol):
    nz = p != 0
    mu = np.where(nz, a / np.where(nz, p, 1.0), 0.0)  # (N, 4)
    eye = np.eye(4, dtype=bool)
    r = a[:, None, :] - mu[:, :, None] * p[:, None, :]  # (N, k, i)
    r = np.where(eye, 0.0, r)
    ti = np.where(r > 0, ub[:, None, :], lb[:, None, :])
    ti = np.where(eye, 0.0, ti)
    big_p = np.where(mu > 0, phi[:, None], plo[:, None])
    v_k = np.sum(a[:, None, :] * ti, -1) + mu * (big_p - np.sum(p[:, None, :] * ti, -1))
    g0 = np.sum(np.maximum(a * lb, a * ub), -1)
    v_k = np.where(nz, v_k, g0[:, None])
    vals = np.concatenate([g0[:, None], v_k], -1)  # (N, 5)
    rr = np.concatenate([a[:, None, :], r], 1)  # (N, 5, 4)
    k = np.argmin(vals, -1)
    rows = np.arange(a.shape[0])
    mus = np.concatenate([np.zeros_like(mu[:, :1]), mu], -1)[rows, k]
    r_sel = rr[rows, k]
    tol = rtol * 8.0 * (1.0 + np.abs(mus)) * (1.0 + np.max(np.abs(a), -1))
    return np.min(vals, -1), np.abs(r_sel) > tol[:, None], np.where(r_sel > 0, ub, lb)


def allocate(prob: dict, weight=0.01, refine_steps=3, tol=1e-4, relax_tol=1e-5):
    """`tvsjax.allocator.solve` for N problems (dict of (N, 4) / (N,) arrays): torques (N, 4)
    [N·m] and status (N,) (the `AllocStatus` bits)."""
    dt = prob["lb"].dtype
    rtol = 16.0 * float(np.finfo(dt).eps)
    ts = TORQUE_SCALE
    eps = dt.type(weight)
    ya = np.max(np.abs(prob["a_eq"]), -1) * ts
    ya = np.where(ya > 0, ya, 1.0).astype(dt)
    pa = np.max(np.abs(prob["p_coef"]), -1) * ts
    pa = np.where(pa > 0, pa, 1.0).astype(dt)
    lb, ub = prob["lb"] / ts, prob["ub"] / ts
    c = prob["direction"][:, None] * prob["c_t2f"] * dt.type(ts / FORCE_SCALE)
    a = prob["a_eq"] * (ts / ya[:, None])
    b = prob["b_eq"] / ya
    p = prob["p_coef"] * (ts / pa[:, None])
    plo0, phi0 = prob["p_lo"] / pa, prob["p_hi"] / pa
    tref = np.zeros_like(lb)  # prev_mix = 0 (default)
    # level 0
    conflict = lb > ub
    mid = np.clip(np.zeros_like(lb), ub, lb)
    lb, ub = np.where(conflict, mid, lb), np.where(conflict, mid, ub)
    # level 1
    rlo = np.sum(np.minimum(p * lb, p * ub), -1)
    rhi = np.sum(np.maximum(p * lb, p * ub), -1)
    empty = plo0 > phi0
    pmid = 0.5 * (plo0 + phi0)
    plo_in, phi_in = np.where(empty, pmid, plo0), np.where(empty, pmid, phi0)
    plo, phi = np.clip(plo_in, rlo, rhi), np.clip(phi_in, rlo, rhi)
    pow_relaxed = empty | (plo_in > rhi + relax_tol) | (phi_in < rlo - relax_tol)
    at_hi, at_lo = (plo_in >= rhi)[:, None], (phi_in <= rlo)[:, None]
    pnz = p != 0
    t_phi, t_plo = np.where(p > 0, ub, lb), np.where(p > 0, lb, ub)
    lb = np.where(at_hi & pnz, t_phi, np.where(at_lo & pnz, t_plo, lb))
    ub = np.where(at_hi & pnz, t_phi, np.where(at_lo & pnz, t_plo, ub))
    # level 2
    amax, fix_hi, t_hi = _knapsack_max(a, p, lb, ub, plo, phi, rtol)
    amin, fix_lo, t_lo = _knapsack_max(-a, p, lb, ub, plo, phi, rtol)
    amin = -amin
    bad = amin > amax
    amid = 0.5 * (amin + amax)
    amin, amax = np.where(bad, amid, amin), np.where(bad, amid, amax)
    bc = np.clip(b, amin, amax)
    yaw_relaxed = np.abs(bc - b) > relax_tol
    y_hi = (b >= amax)[:, None]
    y_lo = (b <= amin)[:, None] & ~y_hi
    fh, fl = y_hi & fix_hi, y_lo & fix_lo
    lb = np.where(fh, t_hi, np.where(fl, t_lo, lb))
    ub = np.where(fh, t_hi, np.where(fl, t_lo, ub))
    b = bc
    status = (
        np.where(yaw_relaxed, 8, 0) | np.where(pow_relaxed, 4, 0) | np.where(conflict.any(-1), 2, 0)
    )
    # stage A: yaw equality, mu = 0
    nz = a != 0
    sa = np.where(nz, a, 1.0)
    bps = np.concatenate([(eps * (lb - tref) - c) / sa, (eps * (ub - tref) - c) / sa], -1)
    bps = np.where(np.concatenate([nz, nz], -1), bps, 0.0)  # (N, 8)
    tk = np.clip(
        tref[:, None] + (c[:, None] + bps[:, :, None] * a[:, None]) / eps, lb[:, None], ub[:, None]
    )
    ph = np.einsum("nki,ni->nk", tk, a)
    below, above = ph <= b[:, None], ph >= b[:, None]
    nu_lo = np.where(below.any(-1), np.max(np.where(below, bps, -np.inf), -1), bps.min(-1))
    nu_hi = np.where(above.any(-1), np.min(np.where(above, bps, np.inf), -1), bps.max(-1))
    ph_lo = np.where(below.any(-1), np.max(np.where(below, ph, -np.inf), -1), b)
    ph_hi = np.where(above.any(-1), np.min(np.where(above, ph, np.inf), -1), b)
    dph = ph_hi - ph_lo
    ok = dph > 0
    frac = np.where(ok, (b - ph_lo) / np.where(ok, dph, 1.0), 0.0)
    nu_a = nu_lo + np.clip(frac, 0.0, 1.0) * (nu_hi - nu_lo)
    t_a = np.clip(tref + (c + nu_a[:, None] * a) / eps, lb, ub)
    w_a = np.sum(p * t_a, -1)
    ptol = rtol * (1.0 + np.sum(np.abs(p * t_a), -1))
    pow_active = (w_a > phi + ptol) | (w_a < plo - ptol)
    pw = np.clip(w_a, plo, phi)
    # stage B: the 33 active sets with yaw and power as equalities
    F, U = _FREE.astype(dt), _UPPER.astype(dt)
    v0 = tref + (c + nu_a[:, None] * a) / eps
    tfix = (1 - F) * (U * ub[:, None] + (1 - U) * lb[:, None]) + F * v0[:, None]  # (N, 33, 4)
    h11, h12, h22 = (a * a) @ F.T / eps, (a * p) @ F.T / eps, (p * p) @ F.T / eps
    r1 = b[:, None] - np.einsum("nki,ni->nk", tfix, a)
    r2 = pw[:, None] - np.einsum("nki,ni->nk", tfix, p)
    dy, dp = _solve2(h11, h12, h22, r1, r2)
    tpat = tfix + F * (dy[..., None] * a[:, None] + dp[..., None] * p[:, None]) / eps
    ey, ep = _solve2(
        h11,
        h12,
        h22,
        b[:, None] - np.einsum("nki,ni->nk", tpat, a),
        pw[:, None] - np.einsum("nki,ni->nk", tpat, p),
    )
    z = np.zeros_like(b[:, None])
    dy, dp = np.concatenate([z, dy + ey], -1), np.concatenate([z, dp + ep], -1)
    tb = np.clip(
        v0[:, None] + (dy[..., None] * a[:, None] + dp[..., None] * p[:, None]) / eps,
        lb[:, None],
        ub[:, None],
    )
    res = np.abs(np.einsum("nki,ni->nk", tb, a) - b[:, None])
    res = res + np.abs(np.einsum("nki,ni->nk", tb, p) - pw[:, None])
    k = np.argmin(res, -1)
    rows = np.arange(b.shape[0])
    lam_y = np.where(pow_active, nu_a + dy[rows, k], nu_a)
    lam_p = np.where(pow_active, dp[rows, k], 0.0)
    pw = np.where(w_a > phi, phi, np.where(w_a < plo, plo, pw))
    act = pow_active.astype(dt)
    for _ in range(refine_steps):
        v = tref + (c + lam_y[:, None] * a + lam_p[:, None] * p) / eps
        t = np.clip(v, lb, ub)
        free = ((v > lb) & (v < ub)).astype(dt)
        g11 = np.sum(free * a * a, -1) / eps
        g12 = act * np.sum(free * a * p, -1) / eps
        g22 = act * np.sum(free * p * p, -1) / eps + (1 - act)
        e1 = b - np.sum(a * t, -1)
        e2 = act * (pw - np.sum(p * t, -1))
        d1, d2 = _solve2(g11, g12, g22, e1, e2)
        lam_y, lam_p = lam_y + d1, act * (lam_p + d2)
    t = np.clip(tref + (c + lam_y[:, None] * a + lam_p[:, None] * p) / eps, lb, ub)
    yaw_res = np.sum(a * t, -1) - b
    pw_t = np.sum(p * t, -1)
    viol = np.maximum(pw_t - phi, 0.0) + np.maximum(plo - pw_t, 0.0)
    finite = np.all(np.isfinite(t), -1)
    conv = (np.abs(yaw_res) <= tol) & (viol <= tol) & finite
    t = np.where(finite[:, None], t, 0.0)
    status = status | np.where(conv, 0, 1)
    return t * ts, status


# --- the loop ------------------------------------------------------------------------------------


class NumpyClosedLoop:
    """The closed loop for N scenarios sharing one plant, controller and driver parameter set
    (the benchmark's case; the manoeuvres differ per scenario) in `dtype`."""

    def __init__(self, scenarios, dtype=np.float32):
        """`scenarios`: a stacked `tvsjax.simulate.Scenario` (leading axis N); parameters are
        taken from scenario 0, the manoeuvre tables per scenario."""
        mod = _load_plant_module()
        dt = np.dtype(dtype)
        self.dtype = dt
        first = lambda tree: __import__("jax").tree.map(lambda x: x[0], tree)  # noqa: E731
        pp = first(scenarios.plant)
        self.plant = mod.NumpyPlant(pp, dtype=dt)
        self._initial = mod.initial
        g = lambda x: np.asarray(x, dtype=dt)  # noqa: E731
        cp = first(scenarios.controller)
        self.period = float(cp.period)
        self.cp = {
            k: g(getattr(cp, k))
            for k in (
                "p_gain i_gain t_gain ku izz r_eff gear c_t2f eta_m p_max t_max "
                "omega_regen_min p_batt p_regen tau_motor k_limit mu_factor_y mu_factor_x "
                "brake_coef mass h_cg cla rho_air roll_split_front"
            ).split()
        }
        geo = cp.geometry
        self.lf, self.lr, self.sf, self.sr = g(geo.lf), g(geo.lr), g(geo.sf), g(geo.sr)
        self.px = np.array([self.lf, self.lf, -self.lr, -self.lr], dtype=dt)
        self.py = np.array([-self.sf, self.sf, -self.sr, self.sr], dtype=dt)
        self.yaw_v = g(cp.yaw_v)
        self.yaw_pchip = PchipInterpolator(np.asarray(cp.yaw_v), np.asarray(cp.yaw_rmax))
        self.st_slope, self.st_coef = g(cp.steering.slope), g(cp.steering.coef)
        t = cp.tire
        self.ctire = mod.NumpyTireModel(t, dt)
        self.r_peak = self.ctire.resultant(self.cp["k_limit"])
        dp = first(scenarios.driver)
        self.dp = {k: g(getattr(dp, k)) for k in ("kp", "ki", "gain_speed", "gain_floor",
                                                    "brake_pressure_max", "wheelbase")}
        self.dp_ratio = g(dp.steering.slope) * dt.type(25.4) * g(dp.steering.coef)[2]
        m = scenarios.manoeuvre
        self.man = {k: g(getattr(m, k)) for k in vars(m)}
        self.plant.p["mu_road"] = (self.plant.p["mu_road"] * self.man["mu_road"]).astype(dt)
        self.n = self.man["v0"].shape[0]

    # stage 1
    def driver(self, ds, t, st):
        m, dp, dt = self.man, self.dp, self.dtype
        n = self.n
        tt = np.full(n, t, dtype=dt)
        speed = np.hypot(st["vx"], st["vy"])
        v_target = _interp_rows(tt, m["speed_t"], m["speed_v"])
        err = v_target - speed
        sched = np.clip(np.abs(speed) / dp["gain_speed"], dp["gain_floor"], 1.0)
        d_raw = sched * (dp["kp"] * err + dp["ki"] * ds["speed_integral"])
        sat = ((d_raw >= 1.0) & (err > 0)) | ((d_raw <= -1.0) & (err < 0))
        integral = ds["speed_integral"] + np.where(sat, 0.0, err * dt.type(self.period))
        d_pi = np.clip(d_raw, -1.0, 1.0)
        idx = np.clip(np.sum(m["pedal_t"] <= tt[:, None], 1) - 1, 0, m["pedal_t"].shape[1] - 1)
        rows = np.arange(n)
        p_w = np.where(tt >= m["pedal_t"][:, 0], m["pedal_w"][rows, idx], 0.0)
        p_val = m["pedal_v"][rows, idx]
        d = np.clip((1.0 - p_w) * d_pi + p_w * p_val, -1.0, 1.0)
        integral = np.where(p_w > 0.5, ds["speed_integral"], integral)
        brake = dp["brake_pressure_max"] * np.clip((-d - 0.5) / 0.5, 0.0, 1.0)
        # pure pursuit
        s = m["path_s"]
        d2 = (m["path_x"] - st["x"][:, None]) ** 2 + (m["path_y"] - st["y"][:, None]) ** 2
        win = (s >= ds["path_s"][:, None] - 2.0) & (s <= ds["path_s"][:, None] + 10.0)
        j = np.argmin(np.where(win, d2, np.inf), 1)
        s_near = s[rows, j]
        look = np.maximum(m["lookahead_min"], m["lookahead_time"] * speed)
        s_t = s_near + look
        qx, qy = _interp_rows(s_t, s, m["path_x"]), _interp_rows(s_t, s, m["path_y"])
        dx, dy = qx - st["x"], qy - st["y"]
        c, sn = np.cos(st["psi"]), np.sin(st["psi"])
        bx, by = c * dx + sn * dy, -sn * dx + c * dy
        l2 = np.maximum(bx * bx + by * by, 1e-6)
        sw_path = np.arctan(dp["wheelbase"] * (2.0 * by / l2)) / self.dp_ratio
        sw = m["path_w"] * sw_path + (1.0 - m["path_w"]) * _interp_rows(
            tt, m["steer_t"], m["steer_v"]
        )
        new = {"speed_integral": integral, "path_s": np.where(m["path_w"] > 0, s_near, 0.0)}
        return new, d, sw, brake

    # stage 3
    def controller(self, cs, st, sw, d, brake_pressure):
        cp, dt = self.cp, self.dtype
        f = dt.type(self.period)
        x = self.st_slope * dt.type(25.4) * np.rad2deg(sw)
        s1, s2, s3, s4 = self.st_coef
        odd, even = s1 * x**3 + s3 * x, s2 * x * x + s4
        th_l, th_r = np.deg2rad(odd - even), np.deg2rad(odd + even)
        speed = np.hypot(st["vx"], st["vy"])
        wb = self.lf + self.lr
        r_des = 0.5 * (th_l + th_r) * speed / (wb + cp["ku"] * speed**2)
        r_max = self.yaw_pchip(np.clip(speed, self.yaw_v[0], self.yaw_v[-1])).astype(dt)
        r_ref = np.clip(r_des, -r_max, r_max)
        e = r_ref - st["r"]
        x_i = cs["x_i"] + f * cp["i_gain"] * e * cs["w"]
        x_t = cs["x_t"] + f * cp["t_gain"] * (cs["a_ach_prev"] - cs["u_prev"])
        u_raw = cp["p_gain"] * e + x_i + x_t
        # estimated loads
        weight = cp["mass"] * G + 0.5 * cp["rho_air"] * cp["cla"] * speed**2
        front, rear = weight * self.lr / wb / 2.0, weight * self.lf / wb / 2.0
        dlong = cp["mass"] * st["ax"] * cp["h_cg"] / wb / 2.0
        dlat = cp["mass"] * st["ay"] * cp["h_cg"]
        df = cp["roll_split_front"] * dlat / (2.0 * self.sf)
        dr = (1.0 - cp["roll_split_front"]) * dlat / (2.0 * self.sr)
        fz = np.maximum(
            np.stack(
                [front - dlong + df, front - dlong - df, rear + dlong + dr, rear + dlong - dr], -1
            ),
            0.0,
        )
        # slips and tire estimates
        z = np.zeros_like(th_l)
        steer4 = np.stack([th_l, th_r, z, z], -1)
        vix = st["vx"][:, None] - st["r"][:, None] * self.py
        viy = st["vy"][:, None] + st["r"][:, None] * self.px
        c, s = np.cos(steer4), np.sin(steer4)
        v_long, v_lat = vix * c + viy * s, -vix * s + viy * c
        a_ = np.abs(v_long)
        den = np.where(a_ >= V_REG, a_, (v_long**2 + V_REG**2) / (2 * V_REG))
        alpha = -np.arctan2(v_lat, den)
        slip = (cp["r_eff"] * st["omega"] - v_long) / den
        fits = self.ctire.fits(fz, 1.0)
        fy = cp["mu_factor_y"] * self.ctire.forces(fits, alpha, slip)[1]
        fxm = cp["mu_factor_x"] * self.ctire.fx_max(fits, alpha, cp["k_limit"], self.r_peak)
        # bounds (controller.torque_bounds)
        omega_m = cp["gear"] * st["omega"]
        brake_torque = cp["brake_coef"] * brake_pressure[:, None]
        t_sl = np.maximum(fxm - np.abs(brake_torque) / cp["r_eff"], 0.0) / cp["c_t2f"]
        w = np.abs(omega_m)
        t_pl = cp["p_max"] * cp["eta_m"] / np.maximum(w, 1e-3)
        decay = math.exp(-self.period / float(cp["tau_motor"])) if cp["tau_motor"] > 0 else 0.0
        t_ml_hi = cp["t_max"] * (1.0 - decay) + cs["t_prev"] * decay
        t_ml_lo = -cp["t_max"] * (1.0 - decay) + cs["t_prev"] * decay
        t_rpm = self.plant.rpm_limit(omega_m)
        ub = np.minimum(
            np.minimum(np.minimum(t_sl, t_pl), cp["t_max"]), np.minimum(t_ml_hi, t_rpm)
        )
        lb = np.maximum(np.maximum(-t_sl, -t_pl), np.maximum(-cp["t_max"], t_ml_lo))
        lb = np.where((w < cp["omega_regen_min"]) & (lb < 0), 0.001, lb)
        # moment arms, anti-windup clamp
        cl, sl, cr, sr = np.cos(th_l), np.sin(th_l), np.cos(th_r), np.sin(th_r)
        one = np.ones_like(th_l)
        arm_x = np.stack(
            [
                self.sf * cl + self.lf * sl,
                -self.sf * cr + self.lf * sr,
                self.sr * one,
                -self.sr * one,
            ],
            -1,
        )
        arm_y = np.stack(
            [
                self.lf * cl - self.sf * sl,
                self.lf * cr + self.sf * sr,
                -self.lr * one,
                -self.lr * one,
            ],
            -1,
        )
        yaw_fy = np.sum(arm_y * fy, -1) / cp["izz"]
        coef = arm_x * cp["c_t2f"] / cp["izz"]
        a_hi = np.sum(np.maximum(coef * lb, coef * ub), -1) + yaw_fy
        a_lo = np.minimum(np.sum(np.minimum(coef * lb, coef * ub), -1) + yaw_fy, a_hi)
        u = np.clip(u_raw, a_lo, a_hi)
        w_new = ((u_raw < a_hi) & (u_raw > a_lo)).astype(dt)
        # allocation problem (allocation.problem.build_problem) and solve
        dd = np.clip(d, -1.0, 1.0)
        braking = dd < 0
        no_regen = braking[:, None] & (omega_m < OMEGA_REGEN_MIN)
        prob = {
            "lb": np.where(no_regen, 0.0, lb).astype(dt),
            "ub": np.where(no_regen, 0.0, ub).astype(dt),
            "c_t2f": np.broadcast_to(cp["c_t2f"], lb.shape),
            "direction": np.where(braking, -1.0, 1.0).astype(dt),
            "a_eq": coef,
            "b_eq": u - yaw_fy,
            "p_coef": omega_m / cp["eta_m"],
            "p_lo": np.where(braking, dd * cp["p_regen"], -cp["p_regen"]).astype(dt),
            "p_hi": np.where(braking, 0.0, dd * cp["p_batt"]).astype(dt),
        }
        torque, status = allocate(prob)
        low = (d < 0)[:, None] & (np.abs(omega_m) < cp["omega_regen_min"])
        torque = np.where(low, 0.0, torque).astype(dt)
        a_ach = np.sum(coef * torque, -1) + yaw_fy
        new = {
            "x_i": x_i,
            "x_t": x_t,
            "w": w_new,
            "u_prev": u,
            "a_ach_prev": a_ach,
            "t_prev": torque,
        }
        return new, torque, status

    def run(self, n_steps: int):
        """`n_steps` controller periods from the manoeuvres' initial speeds; returns the final
        plant state dict, the last torques and the status flags (N,)."""
        dt, n = self.dtype, self.n
        st = self._initial(n, self.man["v0"], float(self.plant.p["r_eff"]), dtype=dt)
        z = np.zeros(n, dtype=dt)
        ds = {"speed_integral": z, "path_s": z}
        cs = {"x_i": z, "x_t": z, "w": np.ones(n, dt), "u_prev": z, "a_ach_prev": z,
              "t_prev": np.zeros((n, 4), dt)}  # fmt: skip
        flags = np.zeros(n, dtype=np.int32)
        distance = np.zeros(n, dtype=dt)
        torque = cs["t_prev"]
        for k in range(n_steps):
            t = k * self.period
            speed = np.hypot(st["vx"], st["vy"])
            ds, d, sw, brake = self.driver(ds, t, st)
            cs, torque, status = self.controller(cs, st, sw, d, brake)
            new = self.plant.step(st, sw, torque, brake, self.period)
            ok = np.all(
                [np.all(np.isfinite(v), axis=tuple(range(1, v.ndim))) for v in new.values()], 0
            )
            st = {key: np.where(ok.reshape((-1,) + (1,) * (v.ndim - 1)), v, st[key])
                  for key, v in new.items()}  # fmt: skip
            distance = distance + 0.5 * (speed + np.hypot(st["vx"], st["vy"])) * dt.type(
                self.period
            )
            flags |= np.where(status != 0, 1, 0).astype(np.int32) | np.where(ok, 0, 8).astype(
                np.int32
            )
        return st, torque, flags


def parity_check(duration=0.6, n=5):
    """Max |NumPy − JAX| over the final plant state and torques, float64, for the benchmark's
    first `n` manoeuvres (bench_closed_loop.scenario_batch) over `duration` seconds."""
    import jax

    from tvsjax import simulate as sim

    spec = importlib.util.spec_from_file_location(
        "bench_closed_loop", HERE / "bench_closed_loop.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    with jax.enable_x64(True):
        sc = bench.scenario_batch(n, duration)
        cfg = sim.SimConfig(duration=duration)
        res = sim.simulate_batch(sc, cfg)
        loop = NumpyClosedLoop(sc, dtype=np.float64)
        st, torque, _ = loop.run(sim.n_periods(cfg, loop.period))
        worst = {}
        for key in ("x", "y", "psi", "vx", "vy", "r", "omega", "e_batt"):
            a = np.asarray(getattr(res.final_plant, key))
            worst[key] = float(np.max(np.abs(a - st[key])) / max(1.0, float(np.max(np.abs(a)))))
        tq = np.asarray(res.trace.torque[:, -1])
        worst["torque"] = float(np.max(np.abs(tq - torque))) / 25.0
        return worst


def main():
    print("parity (max |jax - numpy| / max(1, |jax|), float64):", parity_check())
    spec = importlib.util.spec_from_file_location(
        "bench_closed_loop", HERE / "bench_closed_loop.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for n in (1, 64, 1024):
        loop = NumpyClosedLoop(bench.scenario_batch(n, 1.0))
        t0 = time.perf_counter()
        loop.run(20)
        el = time.perf_counter() - t0
        print(f"numpy closed loop float32: N={n:5d}  {n * 20 / el:10.0f} car-steps/s")


if __name__ == "__main__":
    main()
