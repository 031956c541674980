"""A straightforward NumPy implementation of the plant and tire step (tvsjax.dynamics), vectorised
over N scenarios (state arrays of shape (N,) and (N, 4)).

Same equations, same ROS2 substep scheme and same Schur solve as `tvsjax.dynamics.step`; the
only difference is the Jacobian of the wheel forces, taken here by forward differences (4 extra
force evaluations per substep) instead of JAX's forward-mode JVPs. It exists for the benchmark
that compares car-steps per second of JAX and NumPy, and `parity_check` compares it with the JAX
step (used by tests/test_dynamics.py).

Usage: `python experiments/numpy_plant.py` runs the parity check and a small timing.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.interpolate import PchipInterpolator

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


class NumpyTireModel:
    """`tvsjax.tire` in NumPy (one `TireParams` for all tires) in `dtype`: the load fits, the
    forces at given fits, and `fx_max`."""

    def __init__(self, t, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        g = lambda x: np.asarray(x, dtype=self.dtype)  # noqa: E731
        self.kx_coef, self.mux_coef, self.muy_coef = g(t.kx_coef), g(t.mux_coef), g(t.muy_coef)
        self.c_fz, self.r_coef = g(t.c_fz), g(t.r_coef)
        self.lam_mux, self.lam_muy = g(t.lambda_mux), g(t.lambda_muy)
        self.pchip = PchipInterpolator(np.asarray(t.c_fz), np.asarray(t.c_val), extrapolate=True)

    def fits(self, fz, mu_road):
        fzc = np.clip(fz, 1.0, self.c_fz[-1])
        kx = np.polyval(self.kx_coef, fzc)
        mux = self.lam_mux * np.polyval(self.mux_coef, fzc) * mu_road
        muy = self.lam_muy * np.polyval(self.muy_coef, fzc) * mu_road
        c = self.pchip(fzc).astype(self.dtype)
        return dict(fz_pos=np.maximum(fz, 0), fz_n=np.maximum(fz, 1.0), kx=kx, mux=mux, muy=muy,
                    c=c, eta0=c * mux / (kx * muy))  # fmt: skip

    def resultant(self, k):
        a, b, c, d = self.r_coef
        return a * np.expm1(b * k) + c * np.expm1(d * k)

    def forces(self, f, alpha, slip):
        return self.forces_tan(f, np.tan(alpha), slip)

    def forces_tan(self, f, tan_a, slip):
        """`tvsjax.tire.forces_at_tan`: the slip angle given by its tangent."""
        kx, mux, muy, c, eta0, fz_n = f["kx"], f["mux"], f["muy"], f["c"], f["eta0"], f["fz_n"]
        s_bar, a_bar = kx * slip / (mux * fz_n), c * tan_a / (muy * fz_n)
        k = np.hypot(s_bar, a_bar)
        s = np.where(k <= 2 * math.pi, np.sin(np.minimum(k, 2 * math.pi) / 4) ** 2, 1.0)
        eta = eta0 + (1 - eta0) * s
        q = eta / eta0
        den = s_bar**2 + (q * a_bar) ** 2
        frac = np.where(den > 0, a_bar**2 / np.where(den > 0, den, 1.0), 0.0)
        lam = np.sqrt(np.maximum(1 - (1 - eta0) * (eta + eta0) * s * frac / eta0**2, 1e-12))
        a, b, cc, d = self.r_coef
        rho = a * b * _expm1_over_x(b * k) + cc * d * _expm1_over_x(d * k)
        load = f["fz_pos"] / fz_n
        return rho * lam * kx * slip * load, rho * lam * q * c * tan_a * load

    def fx_max(self, f, alpha, k_limit, r_peak):
        """`tvsjax.tire.fx_max` at the fits `f`, slip angle alpha, combined slip `k_limit`
        whose resultant is `r_peak`."""
        a_bar = f["c"] * np.tan(alpha) / (f["muy"] * f["fz_n"])
        s_max = np.sqrt(np.maximum(k_limit**2 - a_bar**2, 0.0))
        sk = np.sin(min(float(k_limit), 2 * math.pi) / 4) ** 2 if k_limit <= 2 * math.pi else 1.0
        q = (f["eta0"] + (1 - f["eta0"]) * sk) / f["eta0"]
        den = np.hypot(s_max, q * a_bar)
        ratio = np.where(den > 0, s_max / np.where(den > 0, den, 1.0), 0.0)
        return f["mux"] * f["fz_pos"] * r_peak * ratio


class NumpyPlant:
    """Plant parameters as NumPy arrays (taken from a `tvsjax.dynamics.PlantParams`, shared by
    all N scenarios) and a vectorised `step`, in `dtype` (float64 by default; the benchmark
    uses the JAX run's dtype)."""

    def __init__(self, params, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        g = lambda x: np.asarray(x, dtype=self.dtype)  # noqa: E731
        self.p = {k: g(getattr(params, k)) for k in _PARAM_NAMES}
        geo = params.geometry
        self.px = np.array([g(geo.lf), g(geo.lf), -g(geo.lr), -g(geo.lr)])
        self.py = np.array([-g(geo.sf), g(geo.sf), -g(geo.sr), g(geo.sr)])
        self.lf, self.lr, self.sf, self.sr = g(geo.lf), g(geo.lr), g(geo.sf), g(geo.sr)
        self.tire_model = NumpyTireModel(params.tire, self.dtype)
        self.st_slope, self.st_coef = g(params.steering.slope), g(params.steering.coef)
        self.n_substeps = params.n_substeps
        # forward-difference step of the Jacobian: 1e-7 in float64, sqrt(eps) otherwise
        self.fd_eps = 1e-7 if self.dtype == np.float64 else float(np.sqrt(np.finfo(self.dtype).eps))

    # --- stages -------------------------------------------------------------------------------

    def wheel_steer(self, sw):
        x = self.st_slope * 25.4 * np.rad2deg(sw)
        s1, s2, s3, s4 = self.st_coef
        odd, even = s1 * x**3 + s3 * x, s2 * x * x + s4
        z = np.zeros_like(x)
        return np.stack([np.deg2rad(odd - even), np.deg2rad(odd + even), z, z], axis=-1)

    def loads(self, vx, ax, ay):
        p = self.p
        wb = self.lf + self.lr
        q = 0.5 * p["rho_air"] * vx**2
        down, drag = q * p["cla"], q * p["cda"] * np.sign(vx)
        front = 0.5 * (p["mass"] * p["g"] * self.lr + down * (self.lr + p["x_cop"])) / wb
        rear = 0.5 * (p["mass"] * p["g"] * self.lf + down * (self.lf - p["x_cop"])) / wb
        dlong = 0.5 * p["h_cg"] * (p["mass"] * ax + drag) / wb
        mh = p["mass"] * ay * p["h_cg"]
        df = p["roll_split_front"] * mh / (2 * self.sf)
        dr = (1 - p["roll_split_front"]) * mh / (2 * self.sr)
        return np.stack(
            [front - dlong + df, front - dlong - df, rear + dlong + dr, rear + dlong - dr], -1
        )

    def rpm_limit(self, omega_m):
        n = np.abs(omega_m) * 60 / (2 * math.pi)
        disc = 66.353**2 - 4 * 0.2667 * (10452 - n)
        root = (66.353 - np.sqrt(np.maximum(disc, 0))) / (2 * 0.2667)
        i = np.minimum(70.0, root)
        return np.maximum((-0.0987 * i * i + 45.799 * i - 129.65) / 100, 0)

    def tire(self, fz, tan_a, slip):
        tm = self.tire_model
        return tm.forces_tan(tm.fits(fz, self.p["mu_road"]), tan_a, slip)

    def slips(self, steer, vx, vy, r, om):
        """Per-wheel tan α = −v_lat/|v_long| (as `tvsjax.dynamics` computes it, no arctan2),
        slip ratio S and S's denominator [m/s], each (N, 4)."""
        p = self.p
        vix, viy = vx - r * self.py, vy + r * self.px
        c, s = np.cos(steer), np.sin(steer)
        v_long, v_lat = vix * c + viy * s, -vix * s + viy * c
        a = np.abs(v_long)
        den = np.where(a >= p["v_reg"], a, (v_long**2 + p["v_reg"] ** 2) / (2 * p["v_reg"]))
        return -v_lat / den, (p["r_eff"] * om - v_long) / den, den

    def wheel_forces(self, fz, steer, brake, vx, vy, r, om):
        """Per-wheel (fx, fy, fxb, fyb, t_brake, t_rr), each (N, 4); vx, vy, r are (N, 4)."""
        p = self.p
        c, s = np.cos(steer), np.sin(steer)
        tan_a, slip, _ = self.slips(steer, vx, vy, r, om)
        fx, fy = self.tire(fz, tan_a, slip)
        u = np.clip((np.abs(om) - p["brake_omega_off"]) / p["brake_fade_width"] + 0.5, 0, 1)
        t_b = p["brake_coef"] * np.maximum(brake, 0)[:, None] * np.sign(om) * u * u * (3 - 2 * u)
        t_rr = p["c_rr"] * np.maximum(fz, 0) * p["r_eff"] * np.tanh(om / p["omega_rr"])
        return np.stack([fx, fy, fx * c - fy * s, fx * s + fy * c, t_b, t_rr])

    def rates(self, y, w, t_wheel):
        p = self.p
        vx, vy, r = y[:, 0], y[:, 1], y[:, 2]
        drag = 0.5 * p["rho_air"] * p["cda"] * vx * np.abs(vx)
        ax = (w[2].sum(-1) - drag) / p["mass"]
        ay = w[3].sum(-1) / p["mass"]
        yaw = (self.px * w[3] - self.py * w[2]).sum(-1) / p["izz"]
        om = (t_wheel - w[4] - w[5] - p["r_eff"] * w[0]) / p["j_wheel"]
        return np.concatenate([np.stack([ax + r * vy, ay - r * vx, yaw], -1), om], -1)

    # --- the step -----------------------------------------------------------------------------

    def step(self, st: dict, steer_wheel, torque, brake, dt):
        """Advance N scenarios by dt (inputs held): `st` dict of arrays as `initial` returns."""
        h = dt / self.n_substeps
        dt = self.dtype
        steer = self.wheel_steer(np.asarray(steer_wheel, dtype=dt))
        torque, brake = np.asarray(torque, dt), np.asarray(brake, dt)
        for _ in range(self.n_substeps):
            st = self._substep(st, steer, torque, brake, h)
        return st

    def _substep(self, st, steer, torque, brake, h):
        p = self.p
        n = st["vx"].shape[0]
        y0 = np.concatenate([np.stack([st["vx"], st["vy"], st["r"]], -1), st["omega"]], -1)
        fz = self.loads(st["vx"], st["ax"], st["ay"])
        om_m = p["gear"] * st["omega"]
        wm = np.maximum(np.abs(om_m), 1.0)
        t_pow = np.minimum(p["t_max"], p["p_max"] * p["eta_m"] / wm)
        lo, hi = -t_pow, np.minimum(t_pow, self.rpm_limit(om_m))
        target = np.clip(torque, lo, hi)
        decay = math.exp(-h / p["tau_motor"]) if p["tau_motor"] > 0 else 0.0
        t_m = np.clip(target + decay * (st["motor_torque"] - target), lo, hi)
        eff = np.where(t_m * st["omega"] >= 0, p["eta_gb"], 1 / p["eta_gb"])
        t_wheel = p["gear"] * eff * t_m

        def forces(y):
            b = lambda x: np.repeat(x[:, None], 4, 1)
            return self.wheel_forces(fz, steer, brake, b(y[:, 0]), b(y[:, 1]), b(y[:, 2]), y[:, 3:])

        w0 = forces(y0)
        dw = np.empty((4,) + w0.shape)  # (dir, quantity, N, 4)
        for j in range(4):
            eps = self.fd_eps * np.maximum(1.0, np.abs(y0[:, j] if j < 3 else y0[:, 3:]))
            yj = y0.copy()
            if j < 3:
                yj[:, j] += eps
                dw[j] = (forces(yj) - w0) / eps[None, :, None]
            else:
                yj[:, 3:] += eps
                dw[j] = (forces(yj) - w0) / eps[None]
        m, izz, jw, reff = p["mass"], p["izz"], p["j_wheel"], p["r_eff"]
        d_own = -(dw[3, 4] + dw[3, 5] + reff * dw[3, 0]) / jw
        # guard as tvsjax.dynamics.linearise: mirrored, floored at spin_floor x the secant
        b = lambda x: np.repeat(x[:, None], 4, 1)  # noqa: E731
        _, slip, den = self.slips(steer, b(y0[:, 0]), b(y0[:, 1]), b(y0[:, 2]), y0[:, 3:])
        big = np.abs(slip) > 1e-4
        secant = np.where(big, w0[0] / np.where(big, slip, 1.0), dw[3, 0] * den / reff)
        d_sec = -(dw[3, 4] + dw[3, 5] + reff * secant * reff / den) / jw
        target = np.minimum(-np.abs(d_own), p["spin_floor"] * d_sec)
        e = (d_own - target) * jw / reff
        dw[3, 0] += e
        dw[3, 2] += e * np.cos(steer)
        dw[3, 3] += e * np.sin(steer)
        vx, vy, r = y0[:, 0], y0[:, 1], y0[:, 2]
        ddrag = p["rho_air"] * p["cda"] * np.abs(vx)
        d_ax = dw[:, 2].sum(-1) / m  # (dir, N)
        d_ay = dw[:, 3].sum(-1) / m
        d_yaw = (self.px * dw[:, 3] - self.py * dw[:, 2]).sum(-1) / izz
        d_om = -(dw[:, 4] + dw[:, 5] + reff * dw[:, 0]) / jw  # (dir, N, 4)
        z = np.zeros(n, dtype=self.dtype)
        j_bb = np.stack(
            [
                np.stack([d_ax[0] - ddrag / m, d_ax[1] + r, d_ax[2] + vy], -1),
                np.stack([d_ay[0] - r, d_ay[1] + z, d_ay[2] - vx], -1),
                np.stack([d_yaw[0], d_yaw[1], d_yaw[2]], -1),
            ],
            1,
        )  # (N, 3, 3)
        j_bw = np.stack(
            [dw[3, 2] / m, dw[3, 3] / m, (self.px * dw[3, 3] - self.py * dw[3, 2]) / izz], 1
        )
        j_wb = np.moveaxis(d_om[:3], 0, -1)  # (N, 4, 3)
        j_ww = d_om[3]
        gh = GAMMA * h
        f0 = self.rates(y0, w0, t_wheel)
        k1 = _solve_arrow(j_bb, j_bw, j_wb, j_ww, gh, f0)
        y_star = y0 + h * k1
        k2 = _solve_arrow(
            j_bb, j_bw, j_wb, j_ww, gh, self.rates(y_star, forces(y_star), t_wheel) - 2 * k1
        )
        y1 = y0 + h * (1.5 * k1 + 0.5 * k2)
        w_star = forces(y_star)

        def lin(w, zz):
            zw = np.concatenate(
                [np.repeat(zz[None, :, :3].transpose(2, 1, 0), 4, -1), zz[None, :, 3:]]
            )
            return w + np.einsum("dqnw,dnw->qnw", dw, zw)

        w1 = 0.5 * (lin(w0, gh * k1) + lin(w_star, gh * k2))
        drag0 = 0.5 * p["rho_air"] * p["cda"] * vx * np.abs(vx)
        vs = y_star[:, 0]
        drag_s = 0.5 * p["rho_air"] * p["cda"] * vs * np.abs(vs)
        drag1 = 0.5 * (drag0 + drag_s + ddrag * gh * (k1[:, 0] + k2[:, 0]))
        ya = 0.5 * (y0 + y1)
        oma = ya[:, 3:]
        c, s = np.cos(steer), np.sin(steer)
        vix = ya[:, :1] - ya[:, 2:3] * self.py
        viy = ya[:, 1:2] + ya[:, 2:3] * self.px
        p_slip = w1[0] * (reff * oma - (vix * c + viy * s)) - w1[1] * (-vix * s + viy * c)
        p_mech = t_m * p["gear"] * oma
        p_batt = np.where(p_mech >= 0, p_mech / p["eta_m"], p_mech * p["eta_m"])
        psi1 = st["psi"] + h * ya[:, 2]
        c0, s0, c1, s1 = np.cos(st["psi"]), np.sin(st["psi"]), np.cos(psi1), np.sin(psi1)
        return dict(
            x=st["x"] + 0.5 * h * (y0[:, 0] * c0 - y0[:, 1] * s0 + y1[:, 0] * c1 - y1[:, 1] * s1),
            y=st["y"] + 0.5 * h * (y0[:, 0] * s0 + y0[:, 1] * c0 + y1[:, 0] * s1 + y1[:, 1] * c1),
            psi=psi1,
            vx=y1[:, 0],
            vy=y1[:, 1],
            r=y1[:, 2],
            omega=y1[:, 3:],
            motor_torque=t_m,
            ax=(w1[2].sum(-1) - drag1) / m,
            ay=w1[3].sum(-1) / m,
            e_batt=st["e_batt"] + h * p_batt.sum(-1),
            e_slip=st["e_slip"] + h * p_slip.sum(-1),
            e_aero=st["e_aero"] + h * drag1 * ya[:, 0],
            e_rr=st["e_rr"] + h * (w1[5] * oma).sum(-1),
            e_brake=st["e_brake"] + h * (w1[4] * oma).sum(-1),
            e_gb=st["e_gb"] + h * (p_mech - t_wheel * oma).sum(-1),
            e_motor=st["e_motor"] + h * (p_batt - p_mech).sum(-1),
        )


_PARAM_NAMES = (
    "mass h_cg izz cda cla x_cop rho_air g roll_split_front c_rr omega_rr r_eff eta_gb eta_m "
    "t_max p_max tau_motor brake_omega_off brake_fade_width v_reg spin_floor j_wheel gear "
    "brake_coef mu_road"
).split()
STATE_NAMES = (
    "x y psi vx vy r omega motor_torque ax ay e_batt e_slip e_aero e_rr e_brake e_gb e_motor"
).split()


def _expm1_over_x(x):
    small = np.abs(x) < 1e-3
    xs = np.where(small, 1.0, x)
    return np.where(small, 1 + x / 2 + x * x / 6, np.expm1(xs) / xs)


def _solve_arrow(j_bb, j_bw, j_wb, j_ww, c, rhs):
    """Batched (I − cJ)x = rhs with the diagonal wheel block eliminated (as in dynamics)."""
    m_bb = np.eye(3, dtype=rhs.dtype) - c * j_bb
    m_bw, m_wb, d = -c * j_bw, -c * j_wb, 1 - c * j_ww
    rb, rw = rhs[:, :3], rhs[:, 3:]
    s = m_bb - np.einsum("nbw,nwk->nbk", m_bw / d[:, None, :], m_wb)
    xb = np.linalg.solve(s, (rb - np.einsum("nbw,nw->nb", m_bw, rw / d))[..., None])[..., 0]
    xw = (rw - np.einsum("nwb,nb->nw", m_wb, xb)) / d
    return np.concatenate([xb, xw], -1)


def initial(n, vx0=0.0, r_eff=0.2228169, dtype=np.float64):
    """N scenarios rolling straight at vx0 [m/s] (scalar or (N,)), arrays of `dtype`."""
    vx0 = np.broadcast_to(np.asarray(vx0, dtype=dtype), (n,)).copy()
    st = {k: np.zeros(n, dtype=dtype) for k in STATE_NAMES}
    st["vx"] = vx0
    st["omega"] = np.repeat((vx0 / np.asarray(r_eff, dtype))[:, None], 4, 1)
    st["motor_torque"] = np.zeros((n, 4), dtype=dtype)
    return st


def parity_check(n_steps=20, n=3, params=None, seed=0):
    """Max relative difference per state field between this NumPy plant and the JAX step, in
    float64, over `n_steps` controller steps of random inputs for `n` scenarios."""
    import jax
    import jax.numpy as jnp

    from tvsjax import dynamics as D

    with jax.enable_x64(True):
        params = D.PlantParams.per22() if params is None else params
        plant = NumpyPlant(params)
        rng = np.random.default_rng(seed)
        v0 = rng.uniform(3.0, 20.0, n)
        st_np = initial(n, v0)
        st_jx = jax.vmap(lambda v: D.PlantState.initial(v, params))(jnp.asarray(v0))
        step = jax.jit(jax.vmap(D.step, in_axes=(None, 0, 0, None)))
        worst = {k: 0.0 for k in STATE_NAMES}
        for _ in range(n_steps):
            sw = rng.uniform(-0.5, 0.5, n)
            tq = rng.uniform(-5.0, 25.0, (n, 4))
            br = rng.uniform(0.0, 0.5, n)
            st_np = plant.step(st_np, sw, tq, br, 0.015)
            st_jx, _ = step(
                params,
                st_jx,
                D.PlantInput(jnp.asarray(sw), jnp.asarray(tq), jnp.asarray(br)),
                0.015,
            )
            for k in STATE_NAMES:
                a, b = np.asarray(getattr(st_jx, k)), st_np[k]
                scale = max(1.0, float(np.max(np.abs(a))))
                worst[k] = max(worst[k], float(np.max(np.abs(a - b))) / scale)
        return worst


def main():
    from tvsjax import dynamics as D

    print("parity (max |jax - numpy| / max(1, |jax|)) per field:")
    for k, v in parity_check().items():
        print(f"  {k:13s} {v:.2e}")
    plant = NumpyPlant(D.PlantParams.per22())
    for n in (1, 64, 1024):
        st = initial(n, 10.0)
        t0 = time.perf_counter()
        steps = 20
        for _ in range(steps):
            st = plant.step(st, np.full(n, 0.2), np.full((n, 4), 10.0), np.zeros(n), 0.015)
        el = time.perf_counter() - t0
        print(f"numpy plant: N={n:5d}  {n * steps / el:10.0f} car-steps/s")


if __name__ == "__main__":
    main()
