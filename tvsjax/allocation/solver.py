"""The differentiable allocator: exact, fixed-work solution of the regularised problem of
TVS_SPEC 7 in closed form (levels 0-2) and by active-set candidates with a differentiated Newton
step (level 3). The method is described on the public face, `tvsjax.allocator`.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.ad_checkpoint import checkpoint_name

from tvsjax._numerics import all_finite, first_index, sum4
from tvsjax.allocation.problem import (
    FORCE_SCALE,
    ORTHANT,
    TORQUE_SCALE,
    AllocationProblem,
    AllocationResult,
    AllocatorConfig,
    AllocStatus,
    battery_power,
)

__all__ = ["solve", "yaw_range"]


# ---------------------------------------------------------------------------------------------
# Closed-form pieces (scaled units): levels 0-2.


def _resolve_bounds(lb, ub):
    """Level 0: where lb > ub, fix the torque to clip(0, ub, lb) (nearest zero)."""
    conflict = lb > ub
    mid = jnp.clip(jnp.zeros_like(lb), ub, lb)
    return jnp.where(conflict, mid, lb), jnp.where(conflict, mid, ub), jnp.any(conflict)


def _power_range(p, lb, ub):
    """Range of p·t over the box (separable, exact)."""
    return jnp.sum(jnp.minimum(p * lb, p * ub)), jnp.sum(jnp.maximum(p * lb, p * ub))


def _rtol(dtype) -> float:
    """Relative rounding tolerance of the working precision (16 ulp)."""
    return 16.0 * float(jnp.finfo(dtype).eps)


def _yaw_tol(a, lb, ub, extra=0.0):
    """Rounding tolerance of a yaw value a·t over the box (scaled units): 16 ulp of the row's
    magnitudes 1 + Σ|a_i|·max(|lb_i|, |ub_i|) (+ `extra`), not differentiated."""
    mag = 1.0 + extra + jnp.sum(jnp.abs(a) * jnp.maximum(jnp.abs(lb), jnp.abs(ub)))
    return jax.lax.stop_gradient(_rtol(a.dtype) * mag)


def _knapsack_max(a, p, lb, ub, plo, phi):
    """max a·t subject to lb ≤ t ≤ ub, plo ≤ p·t ≤ phi (assumed non-empty). Exact.

    Dual: min over μ of g(μ) = Σ max((a−μp)·lb, (a−μp)·ub) + max(μ·plo, μ·phi), convex and
    piecewise linear with kinks at μ = 0 and μ = a_k/p_k, so the minimum is at one of these
    five points. g at the kink of motor k is evaluated in the primal form
    Σ_{i≠k} a_i t_i + (a_k/p_k)(P − Σ_{i≠k} p_i t_i) (same value, no cancellation of large
    terms when p_k is small), whose derivative is also the derivative of the optimal value.

    Returns (value, fixed, t_fixed): the motors whose reduced cost a_i − μ*p_i is not zero
    (to the working precision) take the value t_fixed on EVERY maximiser (the optimal face).
    """
    nz = p != 0
    mu = jnp.where(nz, a / jnp.where(nz, p, 1.0), 0.0)  # (4,) kink of each motor
    r = a[None, :] - mu[:, None] * p[None, :]  # (k, i) reduced costs at kink k
    eye = jnp.eye(4, dtype=bool)
    r = jnp.where(eye, 0.0, r)  # motor k itself is the partial one
    ti = jnp.where(r > 0, ub[None, :], lb[None, :])
    ti = jnp.where(eye, 0.0, ti)
    big_p = jnp.where(mu > 0, phi, plo)
    v_k = sum4(a[None, :] * ti) + mu * (big_p - sum4(p[None, :] * ti))  # not jnp.sum: speed
    g0 = sum4(jnp.maximum(a * lb, a * ub))
    v_k = jnp.where(nz, v_k, g0)
    vals = jnp.concatenate([g0[None], v_k])
    rr = jnp.concatenate([a[None, :], r], axis=0)  # (5, 4)
    k = jnp.argmin(vals)
    mus = jnp.concatenate([jnp.zeros((1,), a.dtype), mu])
    r_sel = rr[k]
    tol = _rtol(a.dtype) * 8.0 * (1.0 + jnp.abs(mus[k])) * (1.0 + jnp.max(jnp.abs(a)))
    fixed = jax.lax.stop_gradient(jnp.abs(r_sel) > tol)
    return jnp.min(vals), fixed, jnp.where(r_sel > 0, ub, lb)


def _yaw_range_scaled(a, p, lb, ub, plo, phi):
    amax, fix_hi, t_hi = _knapsack_max(a, p, lb, ub, plo, phi)
    amin, fix_lo, t_lo = _knapsack_max(-a, p, lb, ub, plo, phi)
    amin = -amin
    bad = amin > amax  # rounding only
    mid = 0.5 * (amin + amax)
    return (jnp.where(bad, mid, amin), jnp.where(bad, mid, amax), (fix_lo, t_lo),
            (fix_hi, t_hi))


# ---------------------------------------------------------------------------------------------
# Level 3: the regularised problem.


def _patterns():
    """Active sets with ≥ 2 free torques: (free mask, at-upper mask) as float arrays (33, 4)."""
    free, upper = [], []
    for nfree in (2, 3, 4):
        for fset in itertools.combinations(range(4), nfree):
            rest = [i for i in range(4) if i not in fset]
            for ups in itertools.product((0.0, 1.0), repeat=len(rest)):
                f = np.zeros(4)
                u = np.zeros(4)
                f[list(fset)] = 1.0
                for i, up in zip(rest, ups, strict=True):
                    u[i] = up
                free.append(f)
                upper.append(u)
    return np.array(free), np.array(upper)


_FREE, _UPPER = _patterns()


def _solve2(h11, h12, h22, r1, r2):
    """Least-squares solution of the symmetric PSD 2×2 system [[h11,h12],[h12,h22]] x = r.

    Regular: Cramer's rule. Near-singular (det ≤ 1e-6·trace², float32-safe): the rank-1
    pseudo-inverse H/trace². Zero matrix: x = 0. Double-where throughout (finite gradients).
    """
    det = h11 * h22 - h12 * h12
    tr = h11 + h22
    tr2 = tr * tr
    regular = det > 1e-6 * tr2
    sdet = jnp.where(regular, det, 1.0)
    x1 = (h22 * r1 - h12 * r2) / sdet
    x2 = (h11 * r2 - h12 * r1) / sdet
    pos = tr2 > 0
    str2 = jnp.where(pos, tr2, 1.0)
    y1 = jnp.where(pos, (h11 * r1 + h12 * r2) / str2, 0.0)
    y2 = jnp.where(pos, (h12 * r1 + h22 * r2) / str2, 0.0)
    return jnp.where(regular, x1, y1), jnp.where(regular, x2, y2)


def _t_of(lam_y, lam_p, tref, c, a, p, eps, lb, ub):
    v = tref + (c + lam_y * a + lam_p * p) / eps
    return jnp.clip(v, lb, ub), v


def _stage_a(tref, c, a, eps, lb, ub, b):
    """Exact ν with μ = 0: a·t(ν) = b, t(ν) = clip(tref + (c + ν a)/ε). Piecewise linear.

    Where a·t(ν) is flat (to rounding, `_yaw_tol`), every motor with a_i ≠ 0 is pinned (a point
    box: level 2's face at a range end) and any ν solves it; ν = 0 is returned then. Otherwise
    rounding chose ν (the programs of forward and reverse mode returned ν of opposite signs),
    and with it the side of a point box on which the unclipped torque falls, which can decide
    the bound whose derivative the torque takes where the two bounds' derivatives differ (an
    orthant box's max(lb, 0), a degenerate slip limit ±0). Observed: reverse mode without the
    period checkpoint 3 % off forward mode on the default job's 16 m/s turn until this.
    """
    nz = a != 0
    sa = jnp.where(nz, a, 1.0)
    bps = jnp.concatenate([(eps * (lb - tref) - c) / sa, (eps * (ub - tref) - c) / sa])
    bps = jnp.where(jnp.concatenate([nz, nz]), bps, 0.0)  # (8,)
    tk = jnp.clip(tref[None, :] + (c[None, :] + bps[:, None] * a[None, :]) / eps, lb, ub)
    phi = tk @ a  # (8,) nondecreasing in ν
    below = phi <= b
    above = phi >= b
    inf = jnp.asarray(jnp.inf, a.dtype)
    nu_lo = jnp.max(jnp.where(below, bps, -inf))
    nu_hi = jnp.min(jnp.where(above, bps, inf))
    nu_min = jnp.min(bps)
    nu_max = jnp.max(bps)
    has_lo = jnp.any(below)
    has_hi = jnp.any(above)
    nu_lo = jnp.where(has_lo, nu_lo, nu_min)
    nu_hi = jnp.where(has_hi, nu_hi, nu_max)
    phi_lo = jnp.max(jnp.where(below, phi, -inf))
    phi_hi = jnp.min(jnp.where(above, phi, inf))
    phi_lo = jnp.where(has_lo, phi_lo, b)
    phi_hi = jnp.where(has_hi, phi_hi, b)
    dphi = phi_hi - phi_lo
    ok = dphi > 0
    frac = jnp.where(ok, (b - phi_lo) / jnp.where(ok, dphi, 1.0), 0.0)
    flat = jnp.max(phi) - jnp.min(phi) <= _yaw_tol(a, lb, ub)
    return jnp.where(flat, 0.0, nu_lo + jnp.clip(frac, 0.0, 1.0) * (nu_hi - nu_lo))


def _stage_b(tref, c, a, p, eps, lb, ub, b, pw, nu_a):
    """Yaw and power both as equalities (a·t = b, p·t = pw): best of the 33 active sets with
    ≥ 2 free torques and of stage A's point (ν_A, 0), by constraint residual.

    Each active set's 2×2 system is solved for the increment from (ν_A, 0), whose unclipped
    torques v0 are O(1) near the solution (no cancellation of the O(1/ε) terms c/ε, ν a/ε).
    """
    F = jnp.asarray(_FREE, a.dtype)
    U = jnp.asarray(_UPPER, a.dtype)
    v0 = tref + (c + nu_a * a) / eps
    tb = (1.0 - F) * (U * ub + (1.0 - U) * lb)  # bound values of the non-free motors
    tfix = tb + F * v0
    h11 = (F @ (a * a)) / eps
    h12 = (F @ (a * p)) / eps
    h22 = (F @ (p * p)) / eps
    r1 = b - tfix @ a
    r2 = pw - tfix @ p
    dy, dp = _solve2(h11, h12, h22, r1, r2)
    # One step of iterative refinement per active set: the residual of the assembled
    # (unclipped) torques is O(1)-accurate, which matters when yaw and power rows are nearly
    # parallel on the free motors (ill-conditioned 2×2).
    tpat = tfix + F * (dy[:, None] * a + dp[:, None] * p) / eps
    ey, ep = _solve2(h11, h12, h22, b - tpat @ a, pw - tpat @ p)
    dy = dy + ey
    dp = dp + ep
    dy = jnp.concatenate([jnp.zeros((1,), a.dtype), dy])
    dp = jnp.concatenate([jnp.zeros((1,), a.dtype), dp])
    t = jnp.clip(v0[None, :] + (dy[:, None] * a + dp[:, None] * p) / eps, lb, ub)
    res = jnp.abs(t @ a - b) + jnp.abs(t @ p - pw)
    k = jnp.argmin(res)
    return nu_a + dy[k], dp[k]


def _newton(lam_y, lam_p, pow_active, tref, c, a, p, eps, lb, ub, b, pw):
    """One dual Newton step at the active set of (ν, μ); μ is held at 0 when power inactive."""
    t, v = _t_of(lam_y, lam_p, tref, c, a, p, eps, lb, ub)
    free = jax.lax.stop_gradient(((v > lb) & (v < ub)).astype(a.dtype))
    act = pow_active.astype(a.dtype)
    h11 = jnp.sum(free * a * a) / eps
    h12 = act * jnp.sum(free * a * p) / eps
    h22 = act * jnp.sum(free * p * p) / eps + (1.0 - act)
    r1 = b - jnp.dot(a, t)
    r2 = act * (pw - jnp.dot(p, t))
    dy, dp = _solve2(h11, h12, h22, r1, r2)
    return lam_y + dy, act * (lam_p + dp)


# ---------------------------------------------------------------------------------------------
# The loss-aware power row (issue 10): P(t) = Σ max(p⁺_i t_i, p⁻_i t_i), convex, monotone.


def _pk(pp, pn, t):
    """Per-motor loss-aware power max(p⁺t, p⁻t) (scaled)."""
    return jnp.maximum(pp * t, pn * t)


def _power_range_kinked(pp, pn, lb, ub):
    """Range of Σ P_i(t_i) over the box (each P_i is monotone, so its ends are at lb, ub)."""
    a, b = _pk(pp, pn, lb), _pk(pp, pn, ub)
    return jnp.sum(jnp.minimum(a, b)), jnp.sum(jnp.maximum(a, b))


_ORTHANTS = np.array(list(itertools.product((0.0, 1.0), repeat=4)))  # (16, 4), 1 = t ≥ 0


def _orthant_max(a, pp, pn, lb, ub, plo, phi):
    """max a·t s.t. box, plo ≤ Σ P_i(t_i) ≤ phi, EXACTLY: the row is linear on each of the 16
    sign orthants, where `_knapsack_max` solves it in closed form; the best feasible orthant
    wins (the floor plo ≤ P makes the feasible set non-convex, so a dual bound alone is not
    exact). Returns (value, fixed, t_fixed) of the winning orthant."""
    S = jnp.asarray(_ORTHANTS, a.dtype)
    lbo = jnp.where(S > 0, jnp.maximum(lb, 0.0)[None], lb[None])
    ubo = jnp.where(S > 0, ub[None], jnp.minimum(ub, 0.0)[None])
    empty = jnp.any(lbo > ubo + _rtol(a.dtype), axis=1)
    lbo = jnp.minimum(lbo, ubo)
    po = jnp.where(S > 0, pp[None], pn[None])
    rlo = sum4(jnp.minimum(po * lbo, po * ubo))  # `_numerics.sum4`, not jnp.sum: speed
    rhi = sum4(jnp.maximum(po * lbo, po * ubo))
    tol = _rtol(a.dtype) * (1.0 + jnp.abs(plo) + jnp.abs(phi))
    feas = ~empty & (rlo <= phi + tol) & (rhi >= plo - tol)
    plo_o = jnp.clip(plo, rlo, rhi)
    phi_o = jnp.clip(phi, rlo, rhi)
    val, fixed, tfix = jax.vmap(_knapsack_max, in_axes=(None, 0, 0, 0, 0, 0))(
        a, po, lbo, ubo, plo_o, phi_o)
    score = jnp.where(jnp.any(feas), jnp.where(feas, val, -jnp.inf), val)
    k = first_index(score >= jnp.max(score))
    return val[k], fixed[k], tfix[k]


def _yaw_range_kinked(a, pp, pn, lb, ub, plo, phi):
    amax, fix_hi, t_hi = _orthant_max(a, pp, pn, lb, ub, plo, phi)
    amin, fix_lo, t_lo = _orthant_max(-a, pp, pn, lb, ub, plo, phi)
    amin = -amin
    bad = amin > amax
    mid = 0.5 * (amin + amax)
    return (jnp.where(bad, mid, amin), jnp.where(bad, mid, amax), (fix_lo, t_lo),
            (fix_hi, t_hi))


def _t_kinked(nu, mu, tref, c, a, pp, pn, eps, lb, ub):
    """Minimiser over the box of the Lagrangian of the loss-aware problem (scaled) with yaw
    multiplier ν and power multiplier μ ≥ 0 (upper power bound):
    ε/2 (t − t_ref)² − (c + ν a)·t + μ Σ max(p⁺t, p⁻t), separable; p⁺ ≥ p⁻, so each motor's
    term is convex with a kink at 0: the positive branch where it is > 0, else the negative
    branch where it is < 0, else 0 (the dead zone), then clipped."""
    g = c + nu * a
    vp = tref + (g - mu * pp) / eps
    vn = tref + (g - mu * pn) / eps
    return jnp.clip(jnp.where(vp > 0, vp, jnp.where(vn < 0, vn, 0.0)), lb, ub)


def _nu_kinked(mu, tref, c, a, pp, pn, eps, lb, ub, b):
    """Exact ν with a·t(ν, μ) = b (clipped into its range) for `_t_kinked`: a·t is monotone
    piecewise linear in ν with breakpoints where a branch meets lb, 0 or ub (24 of them), so
    evaluating it there and interpolating in the bracket is exact (like `_stage_a`)."""
    nz = a != 0
    sa = jnp.where(nz, a, 1.0)
    xs = jnp.stack([lb, ub, jnp.zeros_like(lb)])  # (3, 4)
    slopes = jnp.stack([pp, pn])  # (2, 4)
    bps = (eps * (xs[:, None, :] - tref) - c + mu * slopes[None, :, :]) / sa  # (3, 2, 4)
    bps = jnp.where(nz, bps, 0.0).reshape(-1)  # (24,)
    tk = jax.vmap(lambda nu: _t_kinked(nu, mu, tref, c, a, pp, pn, eps, lb, ub))(bps)
    phi = tk @ a
    below, above = phi <= b, phi >= b
    inf = jnp.asarray(jnp.inf, a.dtype)
    has_lo, has_hi = jnp.any(below), jnp.any(above)
    nu_lo = jnp.where(has_lo, jnp.max(jnp.where(below, bps, -inf)), jnp.min(bps))
    nu_hi = jnp.where(has_hi, jnp.min(jnp.where(above, bps, inf)), jnp.max(bps))
    phi_lo = jnp.where(has_lo, jnp.max(jnp.where(below, phi, -inf)), b)
    phi_hi = jnp.where(has_hi, jnp.min(jnp.where(above, phi, inf)), b)
    dphi = phi_hi - phi_lo
    ok = dphi > 0
    frac = jnp.where(ok, (b - phi_lo) / jnp.where(ok, dphi, 1.0), 0.0)
    return nu_lo + jnp.clip(frac, 0.0, 1.0) * (nu_hi - nu_lo)


_MU_RANGE = (1e-6, 1e4)
"""Bracket of the scaled power multiplier searched by `_dual_orthant` (scaled units: c, p and
the torques are O(1), ε = O(0.01), so μ ≈ c/p = O(1) binds; the bracket is ~10 decades wide)."""
_MU_ITERATIONS = 16


def _dual_orthant(tref, c, a, pp, pn, eps, lb, ub, b, phi):
    """Sign pattern (True: t ≥ 0) of the loss-aware optimum when the UPPER power bound binds.

    The dual h(μ) = max_ν min_t L(t, ν, μ) is concave, and its slope P(t(ν*(μ), μ)) − P_hi is
    non-increasing in μ, so a bisection on log μ over `_MU_RANGE` (fixed `_MU_ITERATIONS`
    steps) finds the multiplier; the inner ν is exact (`_nu_kinked`). Only the signs are used:
    the linear solver then solves the problem exactly on that orthant and is what is
    differentiated. Not differentiated itself (callers pass stop-gradient data).
    """
    def power(lmu):
        mu = jnp.exp(lmu)
        nu = _nu_kinked(mu, tref, c, a, pp, pn, eps, lb, ub, b)
        t = _t_kinked(nu, mu, tref, c, a, pp, pn, eps, lb, ub)
        return jnp.sum(_pk(pp, pn, t)), t

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        over = power(mid)[0] > phi
        return jnp.where(over, mid, lo), jnp.where(over, hi, mid)

    dt = a.dtype
    lo0 = jnp.asarray(np.log(_MU_RANGE[0]), dt)
    hi0 = jnp.asarray(np.log(_MU_RANGE[1]), dt)
    _, hi = jax.lax.fori_loop(0, _MU_ITERATIONS, body, (lo0, hi0))
    return power(hi)[1] >= 0


def _orthant_box(sigma, lb, ub):
    """The box of the sign orthant `sigma` (True: t ≥ 0): [max(lb, 0), ub] or [lb, min(ub, 0)]
    (empty halves collapse to their nearest point)."""
    lo = jnp.where(sigma, jnp.maximum(lb, 0.0), lb)
    hi = jnp.where(sigma, ub, jnp.minimum(ub, 0.0))
    return jnp.minimum(lo, hi), hi



class _Scaled(eqx.Module):
    lb: Array
    ub: Array
    c: Array
    a: Array
    b: Array
    p: Array
    plo: Array
    phi: Array
    tref: Array
    ya: Array  # yaw row scale, rad/s² per unit of scaled a·t
    pa: Array  # power row scale, W per unit of scaled p·t
    bmag: Array  # (|b_eq| + |yaw_offset|)/ya: the yaw target's rounding scale
    pn: Array | None = None  # loss-aware row: slopes for t < 0 (p holds those for t > 0)


def _scale(prob: AllocationProblem, prev_mix) -> _Scaled:
    ts = TORQUE_SCALE
    ya = jax.lax.stop_gradient(jnp.max(jnp.abs(prob.a_eq)) * ts)
    ya = jnp.where(ya > 0, ya, 1.0)
    pmax = jnp.max(jnp.abs(prob.p_coef))
    if prob.p_coef_neg is not None:
        pmax = jnp.maximum(pmax, jnp.max(jnp.abs(prob.p_coef_neg)))
    pa = jax.lax.stop_gradient(pmax * ts)
    pa = jnp.where(pa > 0, pa, 1.0)
    pn = None if prob.p_coef_neg is None else prob.p_coef_neg * (ts / pa)
    return _Scaled(
        lb=prob.lb / ts, ub=prob.ub / ts,
        c=prob.direction * prob.c_t2f * (ts / FORCE_SCALE),
        a=prob.a_eq * (ts / ya), b=prob.b_eq / ya,
        p=prob.p_coef * (ts / pa), plo=prob.p_lo / pa, phi=prob.p_hi / pa,
        tref=prev_mix * prob.t_prev / ts, ya=ya, pa=pa, pn=pn,
        bmag=jax.lax.stop_gradient((jnp.abs(prob.b_eq) + jnp.abs(prob.yaw_offset)) / ya),
    )


def _levels(s: _Scaled, relax_tol):
    """Levels 0-2 (scaled): resolved box, power interval, yaw range, clipped target, flags.

    Lexicographic: when a level's target lies outside what the levels above allow, the next
    level works on the optimal FACE of that level (the motors whose value is the same on every
    optimum are fixed there), so that level 3 never sees a degenerate feasible set.
    """
    lb, ub, conflict = _resolve_bounds(s.lb, s.ub)
    p = s.p
    if s.pn is None:
        rlo, rhi = _power_range(p, lb, ub)
    else:
        rlo, rhi = _power_range_kinked(p, s.pn, lb, ub)
    empty = s.plo > s.phi
    mid = 0.5 * (s.plo + s.phi)
    plo_in = jnp.where(empty, mid, s.plo)
    phi_in = jnp.where(empty, mid, s.phi)
    plo = jnp.clip(plo_in, rlo, rhi)
    phi = jnp.clip(phi_in, rlo, rhi)
    pow_relaxed = empty | (plo_in > rhi + relax_tol) | (phi_in < rlo - relax_tol)
    # Level-1 face: power held at the box maximum (minimum) fixes every motor with p_i != 0.
    at_hi = jax.lax.stop_gradient(plo_in >= rhi)
    at_lo = jax.lax.stop_gradient(phi_in <= rlo)
    pnz = p != 0
    t_phi = jnp.where(p > 0, ub, lb)
    t_plo = jnp.where(p > 0, lb, ub)
    lb = jnp.where(at_hi & pnz, t_phi, jnp.where(at_lo & pnz, t_plo, lb))
    ub = jnp.where(at_hi & pnz, t_phi, jnp.where(at_lo & pnz, t_plo, ub))
    if s.pn is None:
        amin, amax, (fix_lo, t_lo), (fix_hi, t_hi) = _yaw_range_scaled(s.a, p, lb, ub, plo, phi)
    else:
        amin, amax, (fix_lo, t_lo), (fix_hi, t_hi) = _yaw_range_kinked(
            s.a, p, s.pn, lb, ub, plo, phi)
    # Level-2 face: yaw held at a_max (a_min) fixes the motors with non-zero reduced cost.
    # A target within `tie` (16 ulp of the row's magnitudes) of a range end is AT that end, in
    # value and derivative: the anti-windup clamp (TVS_SPEC 6) sends u = a± exactly, summed along
    # another path than amax, so rounding decided the side, and with it the derivative, differently
    # in forward and reverse mode. Default job: such gaps ≤ 4 ulp, the next ≥ 4.5e4 ulp.
    tie = _yaw_tol(s.a, lb, ub, s.bmag)
    y_hi = jax.lax.stop_gradient(s.b >= amax - tie)
    y_lo = jax.lax.stop_gradient(s.b <= amin + tie) & ~y_hi
    b = jnp.where(y_hi, amax, jnp.where(y_lo, amin, s.b))
    # relaxed: the target lay OUTSIDE the range by more than relax_tol (a target snapped to an
    # end from inside, by at most `tie`, which may exceed relax_tol in float32, is not)
    yaw_relaxed = jnp.abs(jnp.clip(s.b, amin, amax) - s.b) > relax_tol
    fh = y_hi & fix_hi
    fl = y_lo & fix_lo
    lb = jnp.where(fh, t_hi, jnp.where(fl, t_lo, lb))
    ub = jnp.where(fh, t_hi, jnp.where(fl, t_lo, ub))
    status = (
        jnp.where(yaw_relaxed, int(AllocStatus.YAW_RELAXED), 0)
        | jnp.where(pow_relaxed, int(AllocStatus.POWER_RELAXED), 0)
        | jnp.where(conflict, int(AllocStatus.BOUNDS_CONFLICT), 0)
    )
    return lb, ub, plo, phi, amin, amax, b, status


def _safe_problem(prob: AllocationProblem):
    leaves = jax.tree_util.tree_leaves(prob)
    ok = all_finite(leaves)
    benign = AllocationProblem(
        lb=jnp.zeros(4), ub=jnp.zeros(4), c_t2f=jnp.ones(4), direction=jnp.ones(()),
        a_eq=jnp.ones(4), b_eq=jnp.zeros(()), yaw_offset=jnp.zeros(()), p_coef=jnp.ones(4),
        p_lo=-jnp.ones(()), p_hi=jnp.ones(()), t_prev=jnp.zeros(4),
        p_coef_neg=None if prob.p_coef_neg is None else jnp.ones(4),
    )
    safe = jax.tree_util.tree_map(
        lambda x, y: jnp.where(ok, x, jnp.asarray(y, x.dtype)), prob, benign
    )
    return safe, ok


def yaw_range(problem: AllocationProblem) -> Array:
    """[a_min, a_max] (2,), rad/s²: yaw accelerations reachable under bounds and power.

    The achieved a_ach = A_eq·T + Σ y_i F_yi/J over {lb ≤ T ≤ ub (level 0 resolved),
    T·ω_m/η_m in the (level-1 resolved) power interval}: TVS_SPEC 6's a⁻/a⁺ with the power
    limit included (a legitimate tightening the spec allows). Exact, closed form.
    """
    s = _scale(problem, 0.0)
    _, _, _, _, amin, amax, _, _ = _levels(s, 0.0)
    return jnp.stack([amin, amax]) * s.ya + problem.yaw_offset


def solve(problem: AllocationProblem, config: AllocatorConfig | None = None) -> AllocationResult:
    """The differentiable allocator (module docstring; TVS_SPEC 7, issue 3 item 3).

    Solves, for one vehicle, the lexicographic problem of the module docstring with the
    regularised force objective at level 3. jit/vmap compatible, fixed work, gradients with
    respect to every field of `problem` and to `config.weight`/`config.prev_mix`. The
    torques always satisfy the (level-0 resolved) bounds exactly; yaw and power hold to the
    working precision. `config` defaults to `AllocatorConfig()`.
    """
    if config is None:
        config = AllocatorConfig()
    if problem.p_coef_neg is not None:
        return _solve_loss_aware(problem, config)
    prob, ok_in = _safe_problem(problem)
    dt = prob.lb.dtype
    eps = jnp.asarray(config.weight, dt)
    s = _scale(prob, jnp.asarray(config.prev_mix, dt))
    lb, ub, plo, phi, amin, amax, b, status = _levels(s, config.relax_tol)
    tref, c, a, p = s.tref, s.c, s.a, s.p

    # Stages A and B only locate the active set; they are not differentiated.
    sg = jax.lax.stop_gradient
    g = [sg(x) for x in (tref, c, a, p, eps, lb, ub, b, plo, phi)]
    tref_, c_, a_, p_, eps_, lb_, ub_, b_, plo_, phi_ = g
    nu_a = _stage_a(tref_, c_, a_, eps_, lb_, ub_, b_)
    t_a, _ = _t_of(nu_a, 0.0, tref_, c_, a_, p_, eps_, lb_, ub_)
    w_a = jnp.dot(p_, t_a)
    ptol = _rtol(dt) * (1.0 + jnp.sum(jnp.abs(p_ * t_a)))
    pow_active = (w_a > phi_ + ptol) | (w_a < plo_ - ptol)
    pw_ = jnp.clip(w_a, plo_, phi_)
    nu_b, mu_b = _stage_b(tref_, c_, a_, p_, eps_, lb_, ub_, b_, pw_, nu_a)
    lam_y = jnp.where(pow_active, nu_b, nu_a)
    lam_p = jnp.where(pow_active, mu_b, 0.0)
    for _ in range(config.refine_steps - 1):
        lam_y, lam_p = _newton(lam_y, lam_p, pow_active, tref_, c_, a_, p_, eps_, lb_, ub_,
                               b_, pw_)
    # The differentiated step: implicit differentiation at the identified active set. The power
    # target is the active bound (differentiable), selected by the non-differentiated test.
    pw = jnp.where(w_a > phi_, phi, jnp.where(w_a < plo_, plo, pw_))
    lam_y, lam_p = _newton(sg(lam_y), sg(lam_p), pow_active, tref, c, a, p, eps, lb, ub, b, pw)
    t, _ = _t_of(lam_y, lam_p, tref, c, a, p, eps, lb, ub)
    pw_t = jnp.dot(p, t)

    yaw_res = jnp.dot(a, t) - b
    pow_viol = jnp.maximum(pw_t - phi, 0.0) + jnp.maximum(plo - pw_t, 0.0)
    finite = jnp.all(jnp.isfinite(t))
    converged = (jnp.abs(yaw_res) <= config.tol) & (pow_viol <= config.tol) & finite
    t = jnp.where(finite & ok_in, t, 0.0)
    status = status | jnp.where(converged, 0, int(AllocStatus.FAILED))
    status = jnp.where(ok_in, status, int(AllocStatus.INVALID_INPUT)).astype(jnp.int32)

    torque = t * TORQUE_SCALE
    return AllocationResult(
        torque=torque,
        yaw_acc=jnp.dot(prob.a_eq, torque) + prob.yaw_offset,
        yaw_target=b * s.ya + prob.yaw_offset,
        yaw_range=jnp.stack([amin, amax]) * s.ya + prob.yaw_offset,
        force=jnp.dot(prob.c_t2f, torque),
        power=battery_power(prob, torque),
        status=status,
        valid=converged & ok_in,
    )


def _solve_loss_aware(problem: AllocationProblem, config: AllocatorConfig) -> AllocationResult:
    """`solve` for the loss-aware power row Σ max(p⁺T, p⁻T) (issue 10).

    The row is linear on each sign orthant of T. **Decision:** the problem is solved exactly
    on one orthant's box with that orthant's slopes by the linear solver (the differentiated
    part). The orthant is the sign pattern of the level-3 minimiser WITHOUT the power row
    (stage A on the full box, yaw at the level-2 target computed with the exact loss-aware yaw
    range) where that minimiser meets the power limit (then it is the optimum; always on a
    straight road at part throttle), else the sign pattern at the power multiplier of
    `_dual_orthant` (the upper power bound binds). A binding regen floor keeps the power-free
    orthant (a feasible, possibly conservative allocation). The mismatch against the exact
    loss-aware solver (`solve_exact`, all orthants) is measured in tests/test_allocator.py and
    experiments/allocator_chatter.py. The status flags are those of the orthant problem.
    """
    sg = jax.lax.stop_gradient
    prob, _ = _safe_problem(problem)
    dt = prob.lb.dtype
    eps = jnp.asarray(config.weight, dt)
    s = _scale(prob, jnp.asarray(config.prev_mix, dt))
    lb, ub, _, phi, _, _, b, _ = _levels(s, config.relax_tol)
    g = [sg(x) for x in (s.tref, s.c, s.a, s.p, s.pn, eps, lb, ub, b, phi)]
    tref_, c_, a_, pp_, pn_, eps_, lb_, ub_, b_, phi_ = g
    nu_a = _stage_a(tref_, c_, a_, eps_, lb_, ub_, b_)
    t_a, _ = _t_of(nu_a, 0.0, tref_, c_, a_, pp_, eps_, lb_, ub_)
    ptol = _rtol(dt) * (1.0 + jnp.sum(jnp.abs(pp_ * t_a)))
    over = jnp.sum(_pk(pp_, pn_, t_a)) > phi_ + ptol
    sigma_dual = _dual_orthant(tref_, c_, a_, pp_, pn_, eps_, lb_, ub_, b_, phi_)
    sigma = checkpoint_name(sg(jnp.where(over, sigma_dual, t_a >= 0)), ORTHANT)  # see ORTHANT
    lo, hi = _orthant_box(sigma, problem.lb, problem.ub)
    lin = AllocationProblem(
        lb=lo, ub=hi, c_t2f=problem.c_t2f, direction=problem.direction, a_eq=problem.a_eq,
        b_eq=problem.b_eq, yaw_offset=problem.yaw_offset,
        p_coef=jnp.where(sigma, problem.p_coef, problem.p_coef_neg), p_lo=problem.p_lo,
        p_hi=problem.p_hi, t_prev=problem.t_prev,
    )
    res = solve(lin, config)
    # the linear solve resolved lb > ub itself; report the original conflict as well
    conflict = jnp.any(problem.lb > problem.ub)
    status = res.status | jnp.where(conflict, int(AllocStatus.BOUNDS_CONFLICT), 0)
    return eqx.tree_at(lambda r: (r.power, r.status), res,
                       (battery_power(problem, res.torque), status.astype(jnp.int32)))
