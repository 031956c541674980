r"""Radt/Milliken non-dimensional combined-slip tire model (TVS_SPEC section 4).

Per tire, with normal load $F_z$ [N], slip angle $\alpha$ [rad] and SAE slip ratio $S$ [-]:

- load-dependent fits: $k_x(F_z) = A_1 F_z + A_2$, $\mu_x(F_z) = B_1F_z^2 + B_2F_z + B_3$,
  $\mu_y(F_z) = C_1F_z^3 + \dots + C_4$, and $C(F_z)$ a PCHIP spline through fitted knots;
- normalised slips $\bar\alpha = C\tan\alpha/(\mu_yF_z)$, $\bar S = k_xS/(\mu_xF_z)$,
  combined slip $k = \sqrt{\bar S^2 + \bar\alpha^2}$ (Milliken RCVD eq. 14.15);
- resultant $R(k) = a e^{bk} + c e^{dk}$ (PER's fit), ratio splitter
  $\eta = \tfrac12(1+\eta_0) - \tfrac12(1-\eta_0)\cos(k/2)$ for $k \le 2\pi$, else 1, with
  $\eta_0 = C\mu_x/(k_x\mu_y)$ (eq. 14.18–14.19);
- forces $F_x = \mu_xF_zRS/\sqrt{S^2+\eta^2\tan^2\alpha}$,
  $F_y = \mu_yF_zR\eta\tan\alpha/\sqrt{S^2+\eta^2\tan^2\alpha}$ (eq. 14.20–14.21).

Sign convention (TVS_SPEC 0): $F_x$ has the sign of $S$, $F_y$ the sign of $\alpha$ (α > 0
produces F_y > 0, to the right). Wheel order, where it matters, is FL, FR, RL, RR.

**Safe evaluation.** The force formulas are 0/0 at $S = \alpha = 0$ and divide by the load.
They are evaluated here in an algebraically identical form that has no removable singularity:
with $\rho(k) = R(k)/k$, $q = \eta/\eta_0$ and $\lambda = k/\sqrt{\bar S^2 + q^2\bar\alpha^2}$,

$$F_x = \rho\,\lambda\,k_x S\,\frac{F_z^+}{F_z^n},\qquad
  F_y = \rho\,\lambda\,q\,C\tan\alpha\,\frac{F_z^+}{F_z^n},$$

where $\rho$ uses $\mathrm{expm1}(x)/x$, $\lambda^2 = 1 - (1-\eta_0)(\eta+\eta_0)
\sin^2(k/4)\,\bar\alpha^2/(\eta_0^2(\bar S^2+q^2\bar\alpha^2))$ (exact, from
$\eta - \eta_0 = (1-\eta_0)\sin^2(k/4)$), $F_z^+ = \max(F_z, 0)$ and
$F_z^n = \max(F_z, F_{z,\mathrm{floor}})$ with `FZ_FLOOR` = 1 N. So at the origin the forces are
0 with the exact small-slip gradients $R'(0)k_x$ and $R'(0)C$; at zero or negative load (wheel
lift) they are 0; for $0 < F_z < 1$ N they fade linearly to 0. The load fits are evaluated at
$F_z$ clipped to [`FZ_FLOOR`, last C knot] (beyond the fitted range the cubic μ_y turns negative:
μ is held at its value at the last knot, the force still grows with $F_z$).

**Decision:** the model uses $R(k) - R(0)$, so a fit with $a + c \ne 0$ still gives zero force at
zero slip. PER's $a = -c = 1.14$ makes this identical to the spec.

PER's fit has $R'(0) = ab + cd \approx 1.133$, so the model is 13 % stiffer at the origin than the
fitted $C$ and $k_x$ (TVS_SPEC 4; a property of the fit, kept as is).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping

import equinox as eqx
import interpax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from tvsjax._errors import UserError
from tvsjax._io import write_json
from tvsjax._numerics import expm1_over_x, safe_norm, safe_sqrt

FZ_FLOOR = 1.0
"""Normal load [N] below which the load fits are held and forces fade linearly to zero."""

TWO_PI = 2.0 * math.pi

_FIELDS = (
    "kx_coef",
    "mux_coef",
    "muy_coef",
    "c_fz",
    "c_val",
    "r_coef",
    "lambda_mux",
    "lambda_muy",
)


def _arr(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


class TireParams(eqx.Module):
    """Fitted tire coefficients; every field is an array leaf (differentiable, vmappable).

    Fields (PER22 names from `startup.m` in brackets, TVS_SPEC 4):

    - `kx_coef` (2,): [A1, A2], $k_x = A_1F_z + A_2$ in N per unit slip, $F_z$ in N.
    - `mux_coef` (3,): [B1, B2, B3], $\\mu_x$ quadratic in $F_z$ (`np.polyval` order).
    - `muy_coef` (4,): [C1, C2, C3, C4], $\\mu_y$ cubic in $F_z$.
    - `c_fz` (n,), `c_val` (n,): knots [N] and values [N/rad] of the PCHIP spline $C(F_z)$
      [`FZ_C`, `C_param`]; knots strictly increasing, first knot (0, 0) in PER's fit.
    - `r_coef` (4,): [a, b, c, d] of $R(k) = ae^{bk} + ce^{dk}$.
    - `lambda_mux`, `lambda_muy` (): surface friction scale factors on $\\mu_x$, $\\mu_y$
      (1 = the Calspan belt the fits were made on).
    """

    kx_coef: Array
    mux_coef: Array
    muy_coef: Array
    c_fz: Array
    c_val: Array
    r_coef: Array
    lambda_mux: Array
    lambda_muy: Array

    def __init__(
        self,
        kx_coef: ArrayLike,
        mux_coef: ArrayLike,
        muy_coef: ArrayLike,
        c_fz: ArrayLike,
        c_val: ArrayLike,
        r_coef: ArrayLike,
        lambda_mux: ArrayLike = 1.0,
        lambda_muy: ArrayLike = 1.0,
    ):
        self.kx_coef = _arr(kx_coef)
        self.mux_coef = _arr(mux_coef)
        self.muy_coef = _arr(muy_coef)
        self.c_fz = _arr(c_fz)
        self.c_val = _arr(c_val)
        self.r_coef = _arr(r_coef)
        self.lambda_mux = _arr(lambda_mux)
        self.lambda_muy = _arr(lambda_muy)

    def __check_init__(self):
        expect = {"kx_coef": 2, "mux_coef": 3, "muy_coef": 4, "r_coef": 4}
        for name, n in expect.items():
            shape = getattr(self, name).shape
            if shape[-1:] != (n,):
                raise UserError(f"TireParams.{name} must have {n} coefficients, got shape {shape}")
        if self.c_fz.shape != self.c_val.shape or self.c_fz.shape[-1] < 2:
            raise UserError(
                "TireParams.c_fz and c_val must have the same length (at least 2 knots), got "
                f"{self.c_fz.shape} and {self.c_val.shape}"
            )

    @classmethod
    def per22(cls) -> TireParams:
        """PER22's fits from the Calspan data, TVS_SPEC 4 (unscaled: Calspan surface)."""
        return cls(
            kx_coef=[39.8344, 813.0780],
            mux_coef=[1.287e-6, -2.325e-3, 3.797],
            muy_coef=[-2.541e-9, 5.279e-6, -3.943e-3, 3.634],
            c_fz=[0.0, 204.13, 427.04, 668.1, 895.72, 1124.40, 1324.40],
            c_val=[0.0, 13757.41, 21278.97, 26666.02, 30253.47, 30313.18, 30313.18],
            r_coef=[1.14, -0.03291, -1.14, -1.027],
            lambda_mux=1.0,
            lambda_muy=1.0,
        )

    def to_dict(self) -> dict[str, list | float]:
        """Plain-Python form (lists and floats), as written by `save_params`."""
        return {name: np.asarray(getattr(self, name)).tolist() for name in _FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "tire parameters") -> TireParams:
        """Inverse of `to_dict`; unknown or missing keys raise `UserError` naming them."""
        unknown = sorted(set(d) - set(_FIELDS))
        missing = [f for f in _FIELDS if f not in d and f not in ("lambda_mux", "lambda_muy")]
        if unknown:
            raise UserError(f"{source}: unknown key(s) {unknown}; expected {list(_FIELDS)}")
        if missing:
            raise UserError(f"{source}: missing key(s) {missing}")
        try:
            vals = {k: np.asarray(d[k], dtype=float) for k in d}
        except (TypeError, ValueError) as exc:
            raise UserError(f"{source}: non-numeric value ({exc})") from None
        for k, v in vals.items():
            if not np.all(np.isfinite(v)):
                raise UserError(f"{source}: {k} contains NaN or Inf")
        if np.any(np.diff(vals["c_fz"]) <= 0):
            raise UserError(f"{source}: c_fz knots must be strictly increasing, got {vals['c_fz']}")
        return cls(**vals)


def save_params(params: TireParams, path: str | os.PathLike) -> None:
    """Write `params` as JSON (atomically): `{"tvsjax_tire_params": 1, "params": {...}}`."""
    write_json(path, {"tvsjax_tire_params": 1, "params": params.to_dict()})


def load_params(path: str | os.PathLike) -> TireParams:
    """Read a parameter file written by `save_params`; bad files raise `UserError`."""
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise UserError(f"{path}: tire parameter file not found") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or "params" not in doc:
        raise UserError(f"{path}: not a tvsjax tire parameter file (no 'params' object)")
    return TireParams.from_dict(doc["params"], source=str(path))


# --- load-dependent fits (TVS_SPEC 4) ---------------------------------------------------------


def _fz_fit(params: TireParams, fz: ArrayLike) -> Array:
    """Load at which the fits are evaluated: clipped to [FZ_FLOOR, last C knot]."""
    return jnp.clip(fz, FZ_FLOOR, params.c_fz[-1])


def kx(params: TireParams, fz: ArrayLike) -> Array:
    """Longitudinal slip stiffness $k_x(F_z) = A_1F_z + A_2$ [N per unit slip]."""
    return jnp.polyval(params.kx_coef, _fz_fit(params, fz))


def mux(params: TireParams, fz: ArrayLike) -> Array:
    """Longitudinal friction coefficient $\\mu_x(F_z)$, including `lambda_mux` [-]."""
    return params.lambda_mux * jnp.polyval(params.mux_coef, _fz_fit(params, fz))


def muy(params: TireParams, fz: ArrayLike) -> Array:
    """Lateral friction coefficient $\\mu_y(F_z)$, including `lambda_muy` [-]."""
    return params.lambda_muy * jnp.polyval(params.muy_coef, _fz_fit(params, fz))


def cornering_stiffness(params: TireParams, fz: ArrayLike) -> Array:
    """Cornering stiffness $C(F_z)$ [N/rad]: PCHIP (monotone cubic, `interpax` "monotonic",
    identical to `scipy.interpolate.PchipInterpolator`) through (`c_fz`, `c_val`)."""
    fzc = _fz_fit(params, fz)
    shape = jnp.shape(fzc)
    flat = jnp.reshape(fzc, (-1,))
    out = interpax.interp1d(flat, params.c_fz, params.c_val, method="monotonic", extrap=True)
    return jnp.reshape(out, shape)


# --- non-dimensional resultant ----------------------------------------------------------------


def resultant(params: TireParams, k: ArrayLike) -> Array:
    """Non-dimensional resultant force $R(k) - R(0)$, $R(k) = ae^{bk} + ce^{dk}$ (TVS_SPEC 4)."""
    a, b, c, d = params.r_coef
    return a * jnp.expm1(b * k) + c * jnp.expm1(d * k)


def _resultant_over_k(params: TireParams, k: ArrayLike) -> Array:
    """$\\rho(k) = (R(k) - R(0))/k$, smooth through k = 0 where it equals $R'(0) = ab + cd$."""
    a, b, c, d = params.r_coef
    return a * b * expm1_over_x(b * k) + c * d * expm1_over_x(d * k)


def k_peak(params: TireParams) -> Array:
    """Combined slip at the peak of R: $k^* = \\ln(cd/(-ab))/(b - d)$ (3.461 for PER22)."""
    a, b, c, d = params.r_coef
    return jnp.log(c * d / (-a * b)) / (b - d)


def _eta_excess(eta0: Array, k: Array) -> Array:
    """$\\eta - \\eta_0 = (1-\\eta_0)\\,s(k)$ with $s = \\sin^2(k/4)$ for k <= 2π, else 1."""
    s = jnp.where(k <= TWO_PI, jnp.square(jnp.sin(jnp.minimum(k, TWO_PI) / 4.0)), 1.0)
    return (1.0 - eta0) * s, s


# --- forces -----------------------------------------------------------------------------------


class _Slip(eqx.Module):
    fz_pos: Array
    fz_n: Array
    kx: Array
    mux: Array
    muy: Array
    c: Array
    tan_a: Array
    s_bar: Array
    a_bar: Array
    eta0: Array


def _normalise(params, fz, alpha, slip, mu_road, stiffness_scale=None) -> _Slip:
    fz = jnp.asarray(fz)
    fz_pos = jnp.maximum(fz, 0.0)
    fz_n = jnp.maximum(fz, FZ_FLOOR)
    kx_ = kx(params, fz)
    mux_ = mux(params, fz) * mu_road
    muy_ = muy(params, fz) * mu_road
    c_ = cornering_stiffness(params, fz)
    if stiffness_scale is not None:  # road surface (tvsjax.surface): scales C and k_x alike
        kx_ = kx_ * stiffness_scale
        c_ = c_ * stiffness_scale
    tan_a = jnp.tan(alpha)
    s_bar = kx_ * slip / (mux_ * fz_n)
    a_bar = c_ * tan_a / (muy_ * fz_n)
    eta0 = c_ * mux_ / (kx_ * muy_)
    return _Slip(fz_pos, fz_n, kx_, mux_, muy_, c_, tan_a, s_bar, a_bar, eta0)


def combined_slip(
    params: TireParams, fz: ArrayLike, alpha: ArrayLike, slip: ArrayLike, mu_road: ArrayLike = 1.0
) -> Array:
    """Combined non-dimensional slip $k = \\sqrt{\\bar S^2 + \\bar\\alpha^2}$ (TVS_SPEC 4)."""
    n = _normalise(params, fz, alpha, slip, mu_road)
    return safe_norm(n.s_bar, n.a_bar)


def tire_forces(
    params: TireParams,
    fz: ArrayLike,
    alpha: ArrayLike,
    slip: ArrayLike,
    mu_road: ArrayLike = 1.0,
    stiffness_scale: ArrayLike | None = None,
) -> tuple[Array, Array]:
    """Longitudinal and lateral tire force (TVS_SPEC 4, eq. 14.20–14.21), in tire axes.

    Args:
        params: tire coefficients (`TireParams`).
        fz: normal load [N], > 0 in compression; <= 0 (wheel lift) gives zero force.
        alpha: slip angle [rad], α > 0 gives F_y > 0 (TVS_SPEC 0); valid |α| < π/2.
        slip: SAE slip ratio S [-], S > 0 driving, gives F_x > 0.
        mu_road: road friction scale multiplying both μ_x and μ_y (plant: 2/3 by default in
            the vehicle model; 1 = Calspan belt). Broadcastable, e.g. one per wheel (split-μ).
        stiffness_scale: road surface scale on both C(F_z) and k_x(F_z) (`tvsjax.surface`);
            None (default) = 1 without an extra operation. Broadcastable like `mu_road`.

    All arguments broadcast together; returns `(fx, fy)` in N with the broadcast shape.
    Finite with finite gradients everywhere, including S = α = 0 and F_z <= 0.
    """
    n = _normalise(params, fz, alpha, slip, mu_road, stiffness_scale)
    k = safe_norm(n.s_bar, n.a_bar)
    excess, s = _eta_excess(n.eta0, k)
    eta = n.eta0 + excess
    q = eta / n.eta0
    beta = q * n.a_bar
    den = jnp.square(n.s_bar) + jnp.square(beta)
    pos = den > 0
    frac = jnp.where(pos, jnp.square(n.a_bar) / jnp.where(pos, den, 1.0), 0.0)
    lam2 = 1.0 - (1.0 - n.eta0) * (eta + n.eta0) * s * frac / jnp.square(n.eta0)
    lam = jnp.sqrt(jnp.maximum(lam2, 1e-12))
    rho = _resultant_over_k(params, k)
    load = n.fz_pos / n.fz_n
    fx = rho * lam * n.kx * slip * load
    fy = rho * lam * q * n.c * n.tan_a * load
    return fx, fy


def fx_max(
    params: TireParams,
    fz: ArrayLike,
    alpha: ArrayLike,
    k_limit: ArrayLike | None = None,
    mu_road: ArrayLike = 1.0,
) -> Array:
    """Largest longitudinal force before sliding at slip angle α (TVS_SPEC 4, the slip limit).

    Evaluates the force formulas at combined slip `k_limit` (default: the peak of R,
    `k_peak(params)`, 3.461 for PER22):
    $\\bar S_{max} = \\sqrt{k_l^2 - \\bar\\alpha^2}$ (0 if $|\\bar\\alpha| \\ge k_l$) and
    $F_{x,max} = \\mu_xF_zR(k_l)\\bar S_{max}/
    \\sqrt{\\bar S_{max}^2 + (\\eta_l/\\eta_0)^2\\bar\\alpha^2}$,
    which equals the spec's form in $S_{max}$ and $\\tan\\alpha$. Returns a magnitude [N] >= 0.
    """
    if k_limit is None:
        k_limit = k_peak(params)
    n = _normalise(params, fz, alpha, 0.0, mu_road)
    s_bar_max = safe_sqrt(jnp.square(k_limit) - jnp.square(n.a_bar))
    excess, _ = _eta_excess(n.eta0, jnp.asarray(k_limit))
    q = (n.eta0 + excess) / n.eta0
    den = safe_norm(s_bar_max, q * n.a_bar)
    ratio = jnp.where(den > 0, s_bar_max / jnp.where(den > 0, den, 1.0), 0.0)
    return n.mux * n.fz_pos * resultant(params, k_limit) * ratio
