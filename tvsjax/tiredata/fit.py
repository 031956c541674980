r"""Fitting the Radt/Milliken tire model (`tvsjax.tire`) to Calspan/TTC data, two ways.

1. `fit_binned`: PER's procedure (TVS_SPEC 4, last paragraph), reproduced step by step.
   Samples are grouped in load bins (±2.5 % around each nominal load):

   - $C(F_z)$: cornering samples with |IA| < 0.5° and |α| < 1°; per bin the least-squares slope
     of |F_y| against |α| [rad]; then knots (0, 0), the bins, and
     ($F_{z,max}$ + 200 N, $C(F_{z,max})$), through which the model draws its PCHIP spline;
   - $\mu_y$: per bin the mean |F_y/F_z| of the top 2.5 % of |F_y| (cornering samples), a cubic
     in $F_z$ through the bins;
   - $k_x$: drive/brake samples with |IA| < 0.5°, |α| < 0.5°, |S| < 0.03; per bin the slope of
     |F_x| against |S|, a line in $F_z$;
   - $\mu_x$: like $\mu_y$ from the drive/brake samples, a quadratic in $F_z$;
   - $R(k) = ae^{bk} + ce^{dk}$: least squares (`scipy.optimize.curve_fit`, started from PER's
     values) to the points $(k, R)$ of all samples, with $k = \sqrt{\bar S^2 + \bar\alpha^2}$ from
     the fits above and $R = \sqrt{(F_x/\mu_xF_z)^2 + (F_y/\mu_yF_z)^2}$ (the model's own
     resultant: eqs. 14.20–14.21 give exactly this for any η).

   Fewer bins than a polynomial needs lower its degree (leading coefficients 0).

2. `fit_gradient`: all model coefficients at once, by Adam (optax, warm-up + cosine-decay
   learning rate) on the weighted least-squares loss
   $\sum_i w_i[(F_{x}(p; F_{z,i}, \alpha_i, S_i) - F_{x,i})^2 + (F_y(\dots) - F_{y,i})^2]/\sum w$
   over the raw samples, started from the binned fit. The optimiser works on unconstrained
   variables that keep the physics positive: $\log k_x$ at the lowest and highest bin load
   (a line positive at both ends), $\log\mu_x$ at 3 loads and $\log\mu_y$ at 4 loads (the
   quadratic / cubic through them), $\log C$ at the interior spline knots (the last knot keeps
   PER's flat extension), and $a = e^{u_1}$, $b = -e^{u_2}$, $c = -e^{u_3}$, $d = -e^{u_4}$
   (the shape of PER's R: rises from 0, one peak, slow fall). Knot loads and the surface
   factors are not fitted.

3. `force_errors` / `fit_report`: RMS and max force error per load bin and overall for both
   methods, JSON-able.

Data conventions are those of `tvsjax.tiredata.ttc` (F_z > 0 in compression, α > 0 gives F_y > 0,
SAE slip ratio), which are the model's (TVS_SPEC 0): the fit is signed, not on magnitudes.

Why this file is long: PER's binned procedure and the global gradient fit share the data
masks, the load bins, the PER-table conversion and the error report that compares them; split
apart, each half would import the other's private helpers.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import tire
from tvsjax._errors import UserError
from tvsjax.tire import TireParams
from tvsjax.tiredata.ttc import TireData

BIN_TOL = 0.025
"""Half-width of a load bin, relative to its centre (PER: ±2.5 %)."""
TOP_FRACTION = 0.025
"""Fraction of the largest |F| per bin averaged for μ (PER: top ~2.5 %)."""
PER_R0 = (1.14, -0.03291, -1.14, -1.027)
"""PER's R(k) coefficients, the starting point of the R fit."""

_DEG = math.pi / 180.0


# ---------------------------------------------------------------------------------------------
# load bins


def detect_load_bins(fz: np.ndarray, *, min_fraction: float = 0.03) -> np.ndarray:
    """Nominal loads [N] of a test programme: the peaks of the F_z histogram.

    Histogram of the loaded samples in 5 N bins, smoothed over 25 N; local maxima holding at
    least `min_fraction` of the samples within ±5 % become bins; each centre is refined to
    the median F_z within ±5 % and centres closer than 10 % are merged (the larger kept).
    """
    fz = np.asarray(fz, dtype=float)
    fz = fz[np.isfinite(fz) & (fz > 20.0)]
    if fz.size < 50:
        raise UserError(f"too few loaded samples ({fz.size}) to find the load bins")
    edges = np.arange(0.0, fz.max() + 10.0, 5.0)
    hist, _ = np.histogram(fz, edges)
    kern = np.ones(5) / 5
    sm = np.convolve(hist, kern, mode="same")
    mids = 0.5 * (edges[1:] + edges[:-1])
    peaks = [
        i for i in range(1, sm.size - 1) if sm[i] >= sm[i - 1] and sm[i] > sm[i + 1] and sm[i] > 0
    ]
    cands = []
    for i in peaks:
        c = mids[i]
        near = fz[np.abs(fz - c) < 0.05 * c]
        if near.size >= min_fraction * fz.size:
            cands.append((float(np.median(near)), near.size))
    cands.sort(key=lambda t: -t[1])
    kept: list[float] = []
    for c, _ in cands:
        if all(abs(c - k) > 0.10 * k for k in kept):
            kept.append(c)
    if not kept:
        raise UserError("no load levels found in F_z (no histogram peak with enough samples)")
    return np.array(sorted(kept))


def _in_bin(fz: np.ndarray, center: float, tol: float) -> np.ndarray:
    return np.abs(fz - center) <= tol * center


def assign_bins(fz: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Index of the nearest bin centre for every sample (for error reports: all samples)."""
    centers = np.asarray(centers, dtype=float)
    return np.argmin(np.abs(np.asarray(fz)[:, None] - centers[None, :]), axis=1)


# ---------------------------------------------------------------------------------------------
# PER's binned fit


@dataclasses.dataclass(frozen=True)
class BinnedFit:
    """Result of `fit_binned`.

    `params`: the fitted `TireParams`. `bins`: per load bin, its centre and the per-bin
    estimates with their sample counts (NaN where a bin had too few samples). `tables`: the
    same coefficients under PER's `startup.m` names (A1, A2, B1–B3, C1–C4, FZ_C, C_param,
    a–d). `k`, `r`: a subsample of the (k, R) points the R fit used (for plots).
    """

    params: TireParams
    bins: list[dict]
    tables: dict
    k: np.ndarray
    r: np.ndarray
    notes: tuple[str, ...] = ()


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(x, y, 1)[0])


def _top_mu(f: np.ndarray, fz: np.ndarray, frac: float) -> tuple[float, int]:
    af = np.abs(f)
    thr = np.quantile(af, 1.0 - frac)
    sel = af >= thr
    return float(np.mean(af[sel] / fz[sel])), int(sel.sum())


def _polyfit_padded(x: np.ndarray, y: np.ndarray, deg: int) -> np.ndarray:
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size == 0:
        raise UserError("no load bin produced an estimate; cannot fit the load dependence")
    d = min(deg, x.size - 1)
    coef = np.polyfit(x, y, d)
    return np.concatenate([np.zeros(deg - d), coef])


def _run_masks(data: TireData) -> tuple[np.ndarray, np.ndarray, list[str]]:
    types = data.run_type()
    corner = types == "cornering"
    drive = types == "drive-brake"
    notes = []
    if not corner.any():
        corner = np.ones(len(data), dtype=bool)
        notes.append("no run detected as cornering: C and mu_y use all samples")
    if not drive.any():
        drive = np.ones(len(data), dtype=bool)
        notes.append("no run detected as drive/brake: k_x and mu_x use all samples")
    return corner, drive, notes


def nondimensional(params: TireParams, fz, alpha, slip, fx, fy) -> tuple[np.ndarray, np.ndarray]:
    """(k, R) of samples under `params` (TVS_SPEC 4): k = sqrt(S̄² + ᾱ²) and the measured
    non-dimensional resultant R = sqrt((F_x/μ_xF_z)² + (F_y/μ_yF_z)²)."""
    fz = np.asarray(fz, dtype=float)
    kx = np.asarray(tire.kx(params, fz), dtype=float)
    mux = np.asarray(tire.mux(params, fz), dtype=float)
    muy = np.asarray(tire.muy(params, fz), dtype=float)
    c = np.asarray(tire.cornering_stiffness(params, fz), dtype=float)
    a_bar = c * np.tan(alpha) / (muy * fz)
    s_bar = kx * np.asarray(slip) / (mux * fz)
    k = np.hypot(s_bar, a_bar)
    r = np.hypot(np.asarray(fx) / (mux * fz), np.asarray(fy) / (muy * fz))
    return k, r


def _r_model(k, a, b, c, d):
    return a * np.exp(b * k) + c * np.exp(d * k)


def fit_binned(
    data: TireData,
    *,
    load_bins: Sequence[float] | None = None,
    bin_tol: float = BIN_TOL,
    top_fraction: float = TOP_FRACTION,
    camber_max_deg: float = 0.5,
    min_samples: int = 8,
) -> BinnedFit:
    """PER's binned fit (module docstring, TVS_SPEC 4). `load_bins` [N] default: detected
    from the data (`detect_load_bins`). Raises `UserError` when the data cannot support a fit
    (no bins, no sample in the linear ranges)."""
    if len(data) == 0:
        raise UserError("no tire data to fit")
    fz, fx, fy = data.fz, data.fx, data.fy
    alpha, slip, camber = data.alpha, data.slip, data.camber
    corner, drive, notes = _run_masks(data)
    centers = detect_load_bins(fz) if load_bins is None else np.sort(np.asarray(load_bins, float))
    if centers.size == 0 or np.any(centers <= 0):
        raise UserError(f"load bins must be positive loads in N, got {centers.tolist()}")
    flat = np.abs(camber) < camber_max_deg * _DEG
    bins = []
    for fzb in centers:
        inb = _in_bin(fz, fzb, bin_tol)
        row: dict = {"fz": float(fzb)}
        m = inb & corner & flat & (np.abs(alpha) < 1.0 * _DEG)
        row["n_c"] = int(m.sum())
        row["c"] = _slope(np.abs(alpha[m]), np.abs(fy[m])) if m.sum() >= min_samples else np.nan
        m = inb & corner
        row["mu_y"], row["n_mu_y"] = (
            _top_mu(fy[m], fz[m], top_fraction) if m.sum() >= min_samples else (np.nan, 0)
        )
        m = inb & drive & flat & (np.abs(alpha) < 0.5 * _DEG) & (np.abs(slip) < 0.03)
        row["n_kx"] = int(m.sum())
        row["kx"] = _slope(np.abs(slip[m]), np.abs(fx[m])) if m.sum() >= min_samples else np.nan
        m = inb & drive
        row["mu_x"], row["n_mu_x"] = (
            _top_mu(fx[m], fz[m], top_fraction) if m.sum() >= min_samples else (np.nan, 0)
        )
        bins.append(row)
    fzc = np.array([b["fz"] for b in bins])
    cval = np.array([b["c"] for b in bins])
    okc = np.isfinite(cval) & (cval > 0)
    if not okc.any():
        raise UserError(
            "no load bin has enough cornering samples with |IA| < "
            f"{camber_max_deg} deg and |SA| < 1 deg to estimate C"
        )
    kx_coef = _polyfit_padded(fzc, np.array([b["kx"] for b in bins]), 1)
    mux_coef = _polyfit_padded(fzc, np.array([b["mu_x"] for b in bins]), 2)
    muy_coef = _polyfit_padded(fzc, np.array([b["mu_y"] for b in bins]), 3)
    fz_knots = np.concatenate([[0.0], fzc[okc], [fzc[okc][-1] + 200.0]])
    c_knots = np.concatenate([[0.0], cval[okc], [cval[okc][-1]]])
    if np.any(np.isnan([b["kx"] for b in bins])) or np.any(np.isnan(cval)):
        notes.append("some load bins had too few samples for C or k_x (NaN in bins)")
    p0 = TireParams(kx_coef, mux_coef, muy_coef, fz_knots, c_knots, PER_R0)

    # R(k) from all loaded samples within the fitted load range
    use = (fz > 0.5 * fzc[0]) & (fz < fz_knots[-1])
    k, r = nondimensional(p0, fz[use], alpha[use], slip[use], fx[use], fy[use])
    fin = np.isfinite(k) & np.isfinite(r)
    k, r = k[fin], r[fin]
    if k.size < 10:
        raise UserError("too few samples to fit R(k)")
    import scipy.optimize

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # OptimizeWarning on covariance: not our concern
            r_coef, _ = scipy.optimize.curve_fit(_r_model, k, r, p0=PER_R0, maxfev=20000)
    except RuntimeError as exc:
        notes.append(f"R(k) fit failed ({exc}); PER's R(k) kept")
        r_coef = np.array(PER_R0)
    params = TireParams(kx_coef, mux_coef, muy_coef, fz_knots, c_knots, r_coef)
    tables = per_tables(params)
    step = max(1, k.size // 20000)
    return BinnedFit(params, bins, tables, k[::step], r[::step], tuple(notes))


def per_tables(params: TireParams) -> dict:
    """Coefficients under PER's `startup.m` names (TVS_SPEC 4 and 9)."""
    kx = np.asarray(params.kx_coef, dtype=float).tolist()
    mux = np.asarray(params.mux_coef, dtype=float).tolist()
    muy = np.asarray(params.muy_coef, dtype=float).tolist()
    r = np.asarray(params.r_coef, dtype=float).tolist()
    return {
        "A1": kx[0],
        "A2": kx[1],
        "B1": mux[0],
        "B2": mux[1],
        "B3": mux[2],
        "C1": muy[0],
        "C2": muy[1],
        "C3": muy[2],
        "C4": muy[3],
        "FZ_C": np.asarray(params.c_fz, dtype=float).tolist(),
        "C_param": np.asarray(params.c_val, dtype=float).tolist(),
        "a": r[0],
        "b": r[1],
        "c": r[2],
        "d": r[3],
    }


# ---------------------------------------------------------------------------------------------
# global fit by gradient descent


def _vander_inv(x: np.ndarray) -> np.ndarray:
    """Inverse Vandermonde (np.polyval order): coef = inv @ values at x."""
    return np.linalg.inv(np.vander(np.asarray(x, dtype=float), x.size))


def _r_raw(r_coef: np.ndarray) -> np.ndarray | None:
    """Shape variables of R, invariant to the μ gauge: log(−b), log(d/b − 1),
    log(cd/(−ab) − 1). None if R does not have PER's shape (a > 0 > c, 0 > b > d, one peak)."""
    a, b, c, d = (float(x) for x in r_coef)
    if not (a > 0 and c < 0 and b < 0 and d < b):
        return None
    q = c * d / (-a * b)
    if not q > 1:
        return None
    return np.array([math.log(-b), math.log(d / b - 1.0), math.log(q - 1.0)])


def _r_normalised(v):
    """R(k) coefficients with the μ gauge fixed: max(R − R(0)) = 1.

    The model is exactly invariant to μ_x, μ_y → sμ_x, sμ_y with R(k) → R(sk)/s (the
    double exponential maps onto itself). Fixing the peak of R to 1 removes that flat
    direction, so μ is the peak friction coefficient. From shape variables v (`_r_raw`):
    b = −e^{v0}, d = b(1 + e^{v1}), a = 1, c = −(1 + e^{v2})·a·b/d, then R divided by its
    peak value P = R(k*) − R(0), k* = ln(cd/(−ab))/(b − d).
    """
    b = -jnp.exp(v[0])
    d = b * (1.0 + jnp.exp(v[1]))
    a = jnp.ones_like(b)
    c = -(1.0 + jnp.exp(v[2])) * a * b / d
    k_star = jnp.log(c * d / (-a * b)) / (b - d)
    peak = a * jnp.expm1(b * k_star) + c * jnp.expm1(d * k_star)
    return jnp.stack([a / peak, b, c / peak, d])


@dataclasses.dataclass(frozen=True)
class _Transform:
    """Maps unconstrained variables (a dict of arrays) to `TireParams` and back."""

    fz_kx: np.ndarray  # (2,)
    fz_mux: np.ndarray  # (3,)
    fz_muy: np.ndarray  # (4,)
    c_fz: np.ndarray  # (n,) fixed knots

    @classmethod
    def for_params(cls, p: TireParams) -> _Transform:
        knots = np.asarray(p.c_fz, dtype=float)
        inner = knots[1:-1] if knots.size > 2 else knots
        lo, hi = float(inner.min()), float(inner.max())
        if hi <= lo:
            hi = lo + 500.0
        return cls(
            fz_kx=np.array([lo, hi]),
            fz_mux=np.linspace(lo, hi, 3),
            fz_muy=np.linspace(lo, hi, 4),
            c_fz=knots,
        )

    def to_params(self, u: dict, like: TireParams) -> TireParams:
        kx_coef = jnp.asarray(_vander_inv(self.fz_kx)) @ jnp.exp(u["kx"])
        mux_coef = jnp.asarray(_vander_inv(self.fz_mux)) @ jnp.exp(u["mux"])
        muy_coef = jnp.asarray(_vander_inv(self.fz_muy)) @ jnp.exp(u["muy"])
        inner = jnp.exp(u["c"])
        c_val = jnp.concatenate([jnp.zeros(1), inner, inner[-1:]])
        r_coef = _r_normalised(u["r"])
        return TireParams(
            kx_coef=kx_coef,
            mux_coef=mux_coef,
            muy_coef=muy_coef,
            c_fz=jnp.asarray(self.c_fz),
            c_val=c_val,
            r_coef=r_coef,
            lambda_mux=like.lambda_mux,
            lambda_muy=like.lambda_muy,
        )

    def from_params(self, p: TireParams) -> dict:
        def pos_log(v, floor):
            return np.log(np.maximum(np.asarray(v, dtype=float), floor))

        r_raw = _r_raw(np.asarray(p.r_coef, dtype=float))
        if r_raw is None:
            r_raw = _r_raw(np.array(PER_R0))
        cv = np.asarray(p.c_val, dtype=float)
        return {
            "kx": pos_log(np.polyval(np.asarray(p.kx_coef), self.fz_kx), 100.0),
            "mux": pos_log(np.polyval(np.asarray(p.mux_coef), self.fz_mux), 0.1),
            "muy": pos_log(np.polyval(np.asarray(p.muy_coef), self.fz_muy), 0.1),
            "c": pos_log(cv[1:-1], 100.0),
            "r": r_raw,
        }


@dataclasses.dataclass(frozen=True)
class GradientFit:
    """Result of `fit_gradient`: fitted `params`, the loss history (one value per step, in
    units of (100 N)² per sample), and the settings."""

    params: TireParams
    loss: np.ndarray
    steps: int
    learning_rate: float


FORCE_SCALE = 100.0
"""Force scale [N] of the loss (conditioning only: loss = mean squared error / scale²)."""


def fit_gradient(
    data: TireData,
    start: TireParams,
    *,
    steps: int = 3000,
    learning_rate: float = 0.02,
    weights: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    progress: bool = True,
    chunk: int = 50,
) -> GradientFit:
    """Global weighted least-squares fit of all coefficients by Adam (module docstring).

    Args:
        data: the samples (`tvsjax.tiredata.ttc.TireData`).
        start: starting parameters (the binned fit); its knot loads are kept.
        steps: optimiser steps; learning_rate: peak Adam step (on log-parameters).
        weights: per-sample weights (default 1); mask: samples used (default: loaded samples
            inside the knot range, F_z > 50 N).
        progress: show a tqdm bar (stderr) with the current loss.
    """
    import optax
    from tqdm.auto import tqdm

    if steps < 0:
        raise UserError(f"steps must be >= 0, got {steps}")
    if not learning_rate > 0:
        raise UserError(f"learning rate must be > 0, got {learning_rate}")
    if mask is None:
        mask = default_mask(data, start)
    w = np.ones(len(data)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(data),) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise UserError(f"weights must be {len(data)} finite values >= 0")
    sel = np.asarray(mask, dtype=bool) & (w > 0)
    if sel.sum() < 10:
        raise UserError(f"too few samples to fit ({int(sel.sum())})")
    dt = jnp.zeros(()).dtype
    arrays = tuple(
        jnp.asarray(np.asarray(v)[sel], dtype=dt)
        for v in (data.fz, data.alpha, data.slip, data.fx, data.fy, w / w[sel].sum())
    )
    tr = _Transform.for_params(start)
    u0 = {k: jnp.asarray(v, dtype=dt) for k, v in tr.from_params(start).items()}

    def loss_fn(u, fz, alpha, slip, fx, fy, wn):
        p = tr.to_params(u, start)
        px, py = tire.tire_forces(p, fz, alpha, slip)
        ex = (px - fx) / FORCE_SCALE
        ey = (py - fy) / FORCE_SCALE
        return jnp.sum(wn * (ex**2 + ey**2))

    n_steps = int(steps)
    sched = optax.warmup_cosine_decay_schedule(
        init_value=0.1 * learning_rate,
        peak_value=learning_rate,
        warmup_steps=max(1, n_steps // 20),
        decay_steps=max(2, n_steps),
        end_value=0.01 * learning_rate,
    )
    opt = optax.adam(sched)
    state = opt.init(u0)
    grad_fn = jax.value_and_grad(loss_fn)

    @functools.partial(jax.jit, static_argnums=0)
    def run_chunk(length, u, state, *arrs):
        def body(carry, _):
            u, s = carry
            val, g = grad_fn(u, *arrs)
            upd, s = opt.update(g, s, u)
            return (optax.apply_updates(u, upd), s), val

        (u, state), vals = jax.lax.scan(body, (u, state), None, length=length)
        return u, state, vals

    losses: list[np.ndarray] = []
    u = u0
    with tqdm(total=n_steps, desc="tire fit (Adam)", disable=not progress, leave=False) as bar:
        done = 0
        while done < n_steps:
            take = min(chunk, n_steps - done)
            u, state, vals = run_chunk(take, u, state, *arrays)
            losses.append(np.asarray(vals))
            done += take
            bar.update(take)
            bar.set_postfix(loss=f"{float(vals[-1]):.4g}")
    params = tr.to_params(u, start)
    loss = np.concatenate(losses) if losses else np.zeros(0)
    if not np.all(np.isfinite(loss)):
        raise UserError("gradient fit diverged (non-finite loss); lower the learning rate (lr)")
    return GradientFit(params, loss, n_steps, float(learning_rate))


def default_mask(data: TireData, params: TireParams) -> np.ndarray:
    """Samples a fit and its report use: F_z > 50 N and inside the spline's knot range."""
    return (data.fz > 50.0) & (data.fz < float(np.asarray(params.c_fz)[-1]))


# ---------------------------------------------------------------------------------------------
# errors and report


def predict(params: TireParams, data: TireData) -> tuple[np.ndarray, np.ndarray]:
    """Model forces (F_x, F_y) [N] at every sample's (F_z, α, S)."""
    fx, fy = jax.jit(tire.tire_forces)(params, data.fz, data.alpha, data.slip)
    return np.asarray(fx, dtype=float), np.asarray(fy, dtype=float)


def _stats(ex: np.ndarray, ey: np.ndarray) -> dict:
    if ex.size == 0:
        return {"n": 0}
    er = np.hypot(ex, ey)
    return {
        "n": int(ex.size),
        "rms_fx": float(np.sqrt(np.mean(ex**2))),
        "rms_fy": float(np.sqrt(np.mean(ey**2))),
        "rms": float(np.sqrt(np.mean(er**2))),
        "max_fx": float(np.max(np.abs(ex))),
        "max_fy": float(np.max(np.abs(ey))),
        "max": float(np.max(er)),
    }


def force_errors(params: TireParams, data: TireData, centers: np.ndarray, mask: np.ndarray) -> dict:
    """RMS and max errors [N] of F_x, F_y and the force vector (|ΔF|), overall and per load
    bin (every masked sample counted in its nearest bin)."""
    fx, fy = predict(params, data)
    ex = (fx - data.fx)[mask]
    ey = (fy - data.fy)[mask]
    idx = assign_bins(data.fz[mask], centers)
    per_bin = []
    for i, c in enumerate(np.asarray(centers, dtype=float)):
        s = _stats(ex[idx == i], ey[idx == i])
        per_bin.append({"fz": float(c), **s})
    return {"overall": _stats(ex, ey), "per_bin": per_bin}


def _finite(obj):
    """Replace NaN by None recursively (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


@dataclasses.dataclass(frozen=True)
class TireFit:
    """Both fits and their report (`fit_tire`)."""

    binned: BinnedFit
    gradient: GradientFit | None
    report: dict

    @property
    def params(self) -> TireParams:
        """The best parameters: the gradient fit if it ran, else the binned fit."""
        return self.gradient.params if self.gradient is not None else self.binned.params


def fit_tire(
    data: TireData,
    *,
    load_bins: Sequence[float] | None = None,
    steps: int = 3000,
    learning_rate: float = 0.02,
    progress: bool = True,
) -> TireFit:
    """PER's binned fit, then the gradient fit from it (`steps` = 0: binned only), and a
    JSON-able report comparing both on the same samples."""
    binned = fit_binned(data, load_bins=load_bins)
    mask = default_mask(data, binned.params)
    grad = None
    if steps > 0:
        grad = fit_gradient(
            data,
            binned.params,
            steps=steps,
            learning_rate=learning_rate,
            mask=mask,
            progress=progress,
        )
    centers = np.array([b["fz"] for b in binned.bins])
    methods = {"binned": force_errors(binned.params, data, centers, mask)}
    if grad is not None:
        methods["gradient"] = force_errors(grad.params, data, centers, mask)
    report = {
        "n_samples": len(data),
        "n_fitted": int(mask.sum()),
        "load_bins": centers.tolist(),
        "bin_tol": BIN_TOL,
        "errors": methods,
        "binned": {"bins": binned.bins, "tables": binned.tables, "notes": list(binned.notes)},
        "gradient": None
        if grad is None
        else {
            "steps": grad.steps,
            "learning_rate": grad.learning_rate,
            "loss_start": float(grad.loss[0]) if grad.loss.size else None,
            "loss_end": float(grad.loss[-1]) if grad.loss.size else None,
            "loss_units": f"mean squared force error / ({FORCE_SCALE:g} N)^2",
            "tables": per_tables(grad.params),
        },
        "data": data.summary(),
    }
    return TireFit(binned, grad, _finite(report))
