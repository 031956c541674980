r"""Torque allocation: the problem of TVS_SPEC section 7, a differentiable solver and an exact one.

One controller step turns the target yaw acceleration `u` (section 6), the torque bounds and the
power limits into four motor torques. Everything here is written for ONE vehicle; batch with
`jax.vmap`. Wheel order FL, FR, RL, RR; torques in N·m at the motor shaft; SAE axes (section 0:
yaw moment > 0 turns right).

The problem (TVS_SPEC 7), with `s = +1` for d ≥ 0 and `s = −1` for d < 0:

    maximise    s · Σ C_T2F,i T_i                        longitudinal force (braking when d < 0)
    subject to  lb ≤ T ≤ ub                               hardware bounds          (level 0)
                P_lo ≤ Σ T_i ω_m,i / η_m ≤ P_hi           power                    (level 1)
                Σ (C_T2F,i x_i / J) T_i = u − Σ y_i F_yi / J    yaw equality       (level 2)

**Infeasible problems: a lexicographic priority** (issue 3, item 1). Each level is met as well as
possible given the levels above it, and the next level works on the set that is left:

* level 0, hardware bounds: where `lb_i > ub_i` (for example `lb := 0.001` at low speed against a
  zero RPM limit, or a negative slip limit under heavy braking) the two bounds conflict;
  **Decision:** the torque is fixed to the value nearest zero between them, `clip(0, ub, lb)`
  (no torque when the bounds disagree), and `status` gets `BOUNDS_CONFLICT`.
* level 1, power: the interval `[P_lo, P_hi]` is intersected with the range of `Σ p_i T_i`
  achievable inside the box (closed form, the box is separable). If they do not meet, the power
  is held at the nearest achievable value (`POWER_RELAXED`): that minimises the power violation.
* level 2, yaw: the range `[a_min, a_max]` of `A_eq·T` over box ∩ power is computed exactly (a
  small LP: a two-sided continuous knapsack, solved in closed form by its dual, see
  `yaw_range`), and the target is clipped into it (`YAW_RELAXED` when it moves). This IS PER's
  secondary optimisation "minimise |A_eq·T − b_eq|" (section 7): its optimal value is the
  distance to the range, and its solutions are exactly the torques with `A_eq·T` = clipped target.
* level 3, force: maximise the force with the yaw equality at the clipped target.

**Regularisation** (issue 3, item 3). The LP optimum is a vertex that jumps, and often is not
unique. The differentiable allocator solves the strongly convex problem

    minimise  −s·Σ C_T2F,i T_i / F_s  +  (ε/2) Σ ((T_i − T_ref,i)/T_s)²,   T_ref = m·T_prev

over the set left by levels 0–2, with `T_s = 25 N·m`, `F_s = 35 1/m · 25 N·m = 875 N`, the
weight `ε = AllocatorConfig.weight` and the mix `m = AllocatorConfig.prev_mix` (default 0).
**Decision:** regularise towards zero (m = 0) by default. Σ T² is proportional to the motors'
copper losses, so among (nearly) equal-force allocations it picks the most efficient one, it
makes the allocation a stateless, continuous function of the controller's quantities (no vertex
chatter), and it bounds the force lost against the LP by (ε/2)·Σ (T_LP,i/T_s)² · F_s. m > 0 adds
a rate penalty towards the previous torques (history dependent); both are array leaves, so
they can be tuned. **Decision:** ε = 0.01 by default, measured (experiments/allocator_report.py,
10⁴ random problems, float32): max torque error against the exact QP 4.4e-4 N·m and max LP
force gap 0.19 % of the box force; ε = 0.02 gives 2.0e-4 N·m / 0.36 %, ε = 0.03 breaks the
0.5 % gap target (0.65 %), ε = 0.003 the 1e-3 N·m accuracy target (float32 rounding of
c + νa + μp is amplified by 1/ε). Larger ε damps torque chatter on nearly degenerate LPs more
(the solution is Lipschitz in the data with a constant ~1/ε), at the cost of force.

**Solver** (`solve`): exact and of fixed work, in float32 or float64.
With multipliers ν (yaw) and μ (power) the minimiser over the box is separable and closed form,
`t(ν, μ) = clip(t_ref + (c + ν a + μ p)/ε, lb, ub)` (scaled units, see below). (A) with μ = 0,
`a·t(ν)` is a monotone piecewise-linear function of ν with 8 breakpoints: the yaw equality is
solved exactly by evaluating it at the breakpoints and interpolating in the bracket. If the
resulting power lies in the interval, that is the optimum (KKT with μ = 0). (B) otherwise the
power is active at the violated side; every active set with at least two free torques (33 of
them) gives (ν, μ) from a 2×2 solve (plus one step of iterative refinement), and the candidate
whose clipped `t(ν, μ)` has the smallest constraint residual is kept (a zero residual
certifies the KKT point). Degenerate feasible sets (a level held at the edge of what the level
above allows) are reduced to their optimal face first (`_levels`), so no multiplier has to go to
infinity. (C) `refine_steps` Newton steps on the dual at the identified active set refine (ν, μ)
in the working precision; the last one is the only step that is differentiated, which is
implicit differentiation of the KKT conditions (the gradient of the exact solution for that
active set). No data-dependent loop, no linear-algebra library call (2×2 systems by hand),
so vmapped batches of any size compile to fused elementwise code.

Scaling: torques by `T_s`, the yaw row by its largest coefficient, the power row by its largest
coefficient; equality-row scaling does not change the solution, so the scale factors are not
differentiated (`stop_gradient`).
"""

from __future__ import annotations

import enum
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "AllocStatus",
    "AllocationProblem",
    "AllocatorConfig",
    "AllocationResult",
    "ExactResult",
    "build_problem",
    "solve",
    "yaw_range",
    "solve_exact",
    "exact_callback",
    "TORQUE_SCALE",
    "FORCE_SCALE",
    "OMEGA_REGEN_MIN",
]

TORQUE_SCALE = 25.0
"""T_s, N·m: the motor torque limit of TVS_SPEC 1, used to scale torques."""
FORCE_SCALE = 35.0 * 25.0
"""F_s, N: rear C_T2F (35 1/m) times T_s, the force unit of the regularised objective."""
OMEGA_REGEN_MIN = 85.0
"""ω_regen_min, rad/s (TVS_SPEC 1): no negative torque below this motor speed."""


class AllocStatus(enum.IntFlag):
    """Per-problem result code (bit flags, combined with `|`; TVS_SPEC 7 and issue 3).

    OPTIMAL (0): every level met; the torques solve the (regularised) problem.
    YAW_RELAXED (1): the yaw target is unreachable under bounds and power; the achieved yaw
        acceleration is the reachable value closest to it (PER's secondary optimisation).
    POWER_RELAXED (2): the power interval cannot be met inside the bounds (or was empty);
        the power is held at the nearest achievable value.
    BOUNDS_CONFLICT (4): lb > ub for some motor; that torque is fixed to clip(0, ub, lb).
    FAILED (8): the final residual exceeds the tolerance (differentiable solver) or the exact
        solver failed even after relaxation; the torques satisfy the bounds but are not trusted.
    INVALID_INPUT (16): a non-finite input; the torques are zero.
    """

    OPTIMAL = 0
    YAW_RELAXED = 1
    POWER_RELAXED = 2
    BOUNDS_CONFLICT = 4
    FAILED = 8
    INVALID_INPUT = 16


class AllocationProblem(eqx.Module):
    """One allocation problem (TVS_SPEC 7) for one vehicle; a leading batch axis for several.

    Build it with `build_problem`. Shapes for one vehicle: (4,) per motor, () otherwise.

    Attributes:
        lb, ub: torque bounds, N·m at the motor shaft (after the low-speed regen rule).
        c_t2f: motor torque -> ground force factors C_T2F, 1/m.
        direction: +1 (maximise driving force, d ≥ 0) or −1 (maximise braking force, d < 0).
        a_eq: yaw-equality coefficients C_T2F,i·x_i/J, rad/s² per N·m.
        b_eq: yaw-equality right-hand side u − Σ y_i F_yi / J, rad/s².
        yaw_offset: Σ y_i F_yi / J, rad/s² (achieved yaw acceleration = a_eq·T + yaw_offset).
        p_coef: power-row coefficients ω_m,i/η_m, W per N·m.
        p_lo, p_hi: power interval for Σ p_coef·T, W.
        t_prev: previous torques, N·m (reference of the optional rate regularisation).
    """

    lb: Array
    ub: Array
    c_t2f: Array
    direction: Array
    a_eq: Array
    b_eq: Array
    yaw_offset: Array
    p_coef: Array
    p_lo: Array
    p_hi: Array
    t_prev: Array


def build_problem(
    *,
    lb: ArrayLike,
    ub: ArrayLike,
    omega_m: ArrayLike,
    c_t2f: ArrayLike,
    arm_x: ArrayLike,
    arm_y: ArrayLike,
    fy: ArrayLike,
    J: ArrayLike,
    u: ArrayLike,
    d: ArrayLike,
    p_batt: ArrayLike,
    p_regen: ArrayLike,
    eta_m: ArrayLike,
    t_prev: ArrayLike,
    omega_regen_min: ArrayLike = OMEGA_REGEN_MIN,
) -> AllocationProblem:
    """Build the allocation problem of TVS_SPEC 7 from the controller's quantities (one vehicle).

    Args (shapes (4,) in wheel order FL, FR, RL, RR, scalars otherwise; vmappable):
        lb, ub: torque bounds of TVS_SPEC 7, N·m at the motor shaft.
        omega_m: motor speeds ω_m = gr·ω_wheel, rad/s.
        c_t2f: C_T2F, 1/m (TVS_SPEC 1).
        arm_x, arm_y: moment arms x_i, y_i of TVS_SPEC 7, m (yaw > 0 turns right).
        fy: the controller's lateral tire-force estimates F_yi, N (> 0 to the right).
        J: the controller's yaw inertia, kg·m² (75 in TVS_SPEC 1).
        u: target yaw acceleration after anti-windup clamping (TVS_SPEC 6), rad/s².
        d: driver input in [−1, 1] (clipped into it); d > 0 accelerator, d < 0 regen.
        p_batt, p_regen: battery discharge and regen power limits, W, both positive.
        eta_m: motor efficiency η_m (scalar or (4,)).
        t_prev: previous motor torques, N·m.
        omega_regen_min: ω_regen_min, rad/s.

    Rules applied here (TVS_SPEC 7):
        * objective sign: maximise driving force for d ≥ 0, braking force for d < 0;
        * "all torques are zero when ω_m < 85 rad/s and d < 0": **Decision:** applied here, per
          motor (lb_i = ub_i = 0 for each motor below ω_regen_min when d < 0), consistent with
          the per-motor low-speed rule `lb := 0.001`; the caller need not do it. (The
          `lb := 0.001` rule itself belongs to the bounds and is the caller's.)
        * yaw equality: A_eq = C_T2F·x/J, b_eq = u − Σ y_i F_yi / J;
        * power row Σ T_i ω_m,i / η_m. **Decision:** the spec's P_regen_lim ≤ Σ ≤ d·P_batt is
          empty for d < 0, so the interval is [−P_regen, d·P_batt] for d ≥ 0 (drive; some regen
          allowed on one side for yaw moment) and [d·P_regen, 0] for d < 0 (regen power
          proportional to the pedal, no net battery discharge while braking). At d = 0 this is
          [−P_regen, 0]: coasting, yaw moment by redistribution only.
    """
    lb = jnp.asarray(lb)
    ub = jnp.asarray(ub)
    omega_m = jnp.asarray(omega_m)
    d = jnp.clip(jnp.asarray(d), -1.0, 1.0)
    braking = d < 0
    direction = jnp.where(braking, -1.0, 1.0).astype(lb.dtype)
    no_regen = braking & (omega_m < omega_regen_min)
    lb = jnp.where(no_regen, 0.0, lb)
    ub = jnp.where(no_regen, 0.0, ub)
    c_t2f = jnp.broadcast_to(jnp.asarray(c_t2f, lb.dtype), (4,))
    a_eq = c_t2f * jnp.asarray(arm_x) / J
    yaw_offset = jnp.sum(jnp.asarray(arm_y) * jnp.asarray(fy)) / J
    b_eq = jnp.asarray(u) - yaw_offset
    p_coef = jnp.broadcast_to(omega_m / jnp.asarray(eta_m), (4,))
    p_lo = jnp.where(braking, d * p_regen, -jnp.asarray(p_regen))
    p_hi = jnp.where(braking, 0.0, d * p_batt)
    dt = jnp.result_type(lb, ub, a_eq, p_coef)
    f = lambda x: jnp.asarray(x, dt)
    return AllocationProblem(
        lb=f(lb), ub=f(ub), c_t2f=f(c_t2f), direction=f(direction), a_eq=f(a_eq),
        b_eq=f(b_eq), yaw_offset=f(yaw_offset), p_coef=f(p_coef), p_lo=f(p_lo), p_hi=f(p_hi),
        t_prev=f(jnp.broadcast_to(jnp.asarray(t_prev), (4,))),
    )


class AllocatorConfig(eqx.Module):
    """Settings of the differentiable allocator (`solve`).

    Attributes:
        weight: ε, the regularisation weight (array leaf, tunable, > 0), in units of
            (full-scale torque)² per F_s of force; see the module docstring. The force lost
            against the LP is at most (ε/2)·Σ(T_LP/T_s)²·F_s, i.e. ≤ 2ε·F_s = 17.5 N at 0.01
            (default; see the Decision in the module docstring).
        prev_mix: m in [0, 1], the regularisation reference T_ref = m·T_prev (array leaf).
            0: towards zero (minimum copper loss, default); 1: towards the previous torques.
        refine_steps: Newton refinement steps at the identified active set (static, ≥ 1);
            the last is the differentiated one.
        tol: residual tolerance, scaled units (static); above it the status gets FAILED.
        relax_tol: how far (scaled units) a target must lie outside its achievable range
            before the status reports the relaxation (static).
    """

    weight: ArrayLike = 0.01
    prev_mix: ArrayLike = 0.0
    refine_steps: int = eqx.field(static=True, default=3)
    tol: float = eqx.field(static=True, default=1e-4)
    relax_tol: float = eqx.field(static=True, default=1e-5)

    def __check_init__(self):
        for name in ("weight", "prev_mix"):
            v = getattr(self, name)
            if isinstance(v, jax.core.Tracer):
                continue
            v = np.asarray(v)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"AllocatorConfig.{name} must be finite, got {v}")
        w = self.weight
        if not isinstance(w, jax.core.Tracer) and np.any(np.asarray(w) <= 0):
            raise ValueError(f"AllocatorConfig.weight must be > 0 (allowed (0, inf)), got {w}")
        m = self.prev_mix
        if not isinstance(m, jax.core.Tracer) and np.any(
            (np.asarray(m) < 0) | (np.asarray(m) > 1)
        ):
            raise ValueError(f"AllocatorConfig.prev_mix must lie in [0, 1], got {m}")
        if self.refine_steps < 1:
            raise ValueError(f"AllocatorConfig.refine_steps must be >= 1, got {self.refine_steps}")


class AllocationResult(eqx.Module):
    """Output of `solve` for one problem (leading batch axes under vmap).

    Attributes:
        torque: (4,) motor torques, N·m.
        yaw_acc: () achieved yaw acceleration a_ach = A_eq·T + Σ y_i F_yi / J, rad/s² (the
            controller's own model, fed to the PI tracking term, TVS_SPEC 6).
        yaw_target: () the yaw acceleration the allocation aimed at: u, or the reachable value
            closest to it when YAW_RELAXED, rad/s².
        yaw_range: (2,) [a_min, a_max], the yaw accelerations reachable under bounds AND power,
            rad/s² (a tighter anti-windup range than TVS_SPEC 6's a⁻, a⁺).
        force: () Σ C_T2F,i T_i, N (longitudinal force, signed, > 0 forward).
        power: () Σ T_i ω_m,i / η_m, W.
        status: () int32, `AllocStatus` flags.
        valid: () bool: finite, residuals within tolerance, input valid.
    """

    torque: Array
    yaw_acc: Array
    yaw_target: Array
    yaw_range: Array
    force: Array
    power: Array
    status: Array
    valid: Array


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
    v_k = jnp.sum(a[None, :] * ti, axis=1) + mu * (big_p - jnp.sum(p[None, :] * ti, axis=1))
    g0 = jnp.sum(jnp.maximum(a * lb, a * ub))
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
    """Exact ν with μ = 0: a·t(ν) = b, t(ν) = clip(tref + (c + ν a)/ε). Piecewise linear."""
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
    return nu_lo + jnp.clip(frac, 0.0, 1.0) * (nu_hi - nu_lo)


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


def _scale(prob: AllocationProblem, prev_mix) -> _Scaled:
    ts = TORQUE_SCALE
    ya = jax.lax.stop_gradient(jnp.max(jnp.abs(prob.a_eq)) * ts)
    ya = jnp.where(ya > 0, ya, 1.0)
    pa = jax.lax.stop_gradient(jnp.max(jnp.abs(prob.p_coef)) * ts)
    pa = jnp.where(pa > 0, pa, 1.0)
    return _Scaled(
        lb=prob.lb / ts, ub=prob.ub / ts,
        c=prob.direction * prob.c_t2f * (ts / FORCE_SCALE),
        a=prob.a_eq * (ts / ya), b=prob.b_eq / ya,
        p=prob.p_coef * (ts / pa), plo=prob.p_lo / pa, phi=prob.p_hi / pa,
        tref=prev_mix * prob.t_prev / ts, ya=ya, pa=pa,
    )


def _levels(s: _Scaled, relax_tol):
    """Levels 0-2 (scaled): resolved box, power interval, yaw range, clipped target, flags.

    Lexicographic: when a level's target lies outside what the levels above allow, the next
    level works on the optimal FACE of that level (the motors whose value is the same on every
    optimum are fixed there), so that level 3 never sees a degenerate feasible set.
    """
    lb, ub, conflict = _resolve_bounds(s.lb, s.ub)
    p = s.p
    rlo, rhi = _power_range(p, lb, ub)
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
    amin, amax, (fix_lo, t_lo), (fix_hi, t_hi) = _yaw_range_scaled(s.a, p, lb, ub, plo, phi)
    b = jnp.clip(s.b, amin, amax)
    yaw_relaxed = jnp.abs(b - s.b) > relax_tol
    # Level-2 face: yaw held at a_max (a_min) fixes the motors with non-zero reduced cost.
    y_hi = jax.lax.stop_gradient(s.b >= amax)
    y_lo = jax.lax.stop_gradient(s.b <= amin) & ~y_hi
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
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    benign = AllocationProblem(
        lb=jnp.zeros(4), ub=jnp.zeros(4), c_t2f=jnp.ones(4), direction=jnp.ones(()),
        a_eq=jnp.ones(4), b_eq=jnp.zeros(()), yaw_offset=jnp.zeros(()), p_coef=jnp.ones(4),
        p_lo=-jnp.ones(()), p_hi=jnp.ones(()), t_prev=jnp.zeros(4),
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

    yaw_res = jnp.dot(a, t) - b
    pw_t = jnp.dot(p, t)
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
        power=jnp.dot(prob.p_coef, torque),
        status=status,
        valid=converged & ok_in,
    )


# ---------------------------------------------------------------------------------------------
# Exact allocator (host, NumPy + qpsolvers): see tvsjax/_allocator_exact.py.

from tvsjax._allocator_exact import ExactResult, exact_callback, solve_exact  # noqa: E402
