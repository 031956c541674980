r"""Slip-minimisation allocation (seed 002 §2.2.6 and ch. 3) on PER22's allocation problem.

The seed's strategy: distribute the wheel forces so that the LARGEST wheel utilisation
(traction force over normal force, seed eq 2.28, T/N = μ_n) is minimal, subject to the force
balance and the hardware limits (seed eq 3.7). On the car the wheel utilisation is
$|F_{x,i}|/(\mu_i F_{z,i})$ (`combined=False`) or $|F_i|/(\mu_i F_{z,i})$ with
$|F_i| = \sqrt{F_{x,i}^2 + F_{y,i}^2}$ and the controller's lateral estimate $F_{y,i}$ held
(`combined=True`), with $F_{x,i} = C_{T2F,i} T_i$ (TVS_SPEC 7). The capacity
$\mathrm{cap}_i = \mu_i F_{z,i}$ is what the controller believes (its load estimate times a
friction estimate); the strategy's point (seed §3.1) is that the distribution is optimal for
ANY true μ that scales all wheels alike.

The epigraph problem, for one vehicle (scaled units: torques by T_s = 25 N·m, forces by
F_s = 875 N, the yaw and power rows by their largest coefficient, as in `allocator`):

    minimise    κ z  +  ρ_F (f⁺ + f⁻)  +  ρ_M (m⁺ + m⁻)  +  (ε/2) Σ t_i²  +  (δ/2) z²
    subject to  Σ c_i t_i − f⁺ + f⁻ = F_d                   demanded force (elastic)
                Σ a_i t_i − m⁺ + m⁻ = b                     yaw equality of TVS_SPEC 7 (elastic)
                lb ≤ t ≤ ub,  P_lo ≤ Σ p_i t_i ≤ P_hi       TVS_SPEC 7 bounds and power row
                cos θ_k |c_i t_i| + sin θ_k |F_y,i| ≤ z cap_i   utilisation (epigraph)
                z, f±, m± ≥ 0

* **x-only** (`combined=False`): θ = {0}, i.e. |c_i t_i| ≤ z cap_i (two rows per wheel).
* **combined**: θ ∈ {0, π/8, π/4, 3π/8, π/2}; the polygon is the tangent outer approximation
  of the circle, so the reported z is at most a factor 1/cos(π/16) = 1.0196 below the true
  combined utilisation (and never above it); |F_y,i| is clipped to 0.99·cap_i (a lateral
  estimate beyond the capacity would fix z by itself). **Decision:** an LP, so the exact path
  stays a qpsolvers LP/QP (qpsolvers has no SOCP), and the error bound is explicit.
  **Limitation** (measured): where one wheel's lateral estimate alone pins z, the other
  torques are set by the regularisation only and float32 may lose them (2 of 400 random
  problems off by 0.6 and 20 N·m, one flagged FAILED); the x-only variant has no such case.
* κ = Σ cap_i / F_s weights z by the total capacity: κ z is the peak utilisation in force
  units, so the force row's multiplier is 1 (scaled) when no bound is active, for any μ·F_z.
  The utilisation rows are divided by cap_i (same constraints, O(1) coefficients on z).
* **Infeasible demand**: `demand_within_reach` applies PER's lexicographic order first (yaw
  target clipped to its reachable range, force demand clipped to PER's maximal force at that
  yaw, both from `allocator.solve`); the closed loop uses it. Beyond that, the force and yaw
  equalities are elastic, with exact L1 penalties
  ρ_F = `force_penalty`, ρ_M = `yaw_penalty`. Whenever the demand can be met with multipliers
  below the penalties (met exactly: exact-penalty theorem) it is met; otherwise the residual is
  the smallest weighted violation, and the status says FORCE_RELAXED / YAW_RELAXED.
  **Decision:** ρ_F = 2, ρ_M = 5 (yaw before force, as PER's lexicographic order of
  TVS_SPEC 7): the force demand is given up only where bounds make its last newton cost more
  than twice the unbounded price (i.e. where it is infeasible or nearly so). Larger penalties
  are exact in more cases but the multipliers (~ρ) enter the barrier matrix as λ²/μ, and with
  ρ = 10/30 float32 lost the torques on 1 of 300 random problems (4.2 N·m); with 2/5 it
  did not (measured, see Solver). `yaw_penalty = 0` frees the yaw moment (the "no yaw
  controller" variant).
* **Regularisation**: (ε/2)Σt² (ε = `weight`, default 1e-2) makes the torques unique (the
  min-max optimum leaves every wheel that is not the most utilised free) and continuous in
  the data, choosing the least copper loss among (nearly) min-max allocations; δ = 1e-6 fixes
  z. It costs at most ε/2·Σt² ≤ 2ε = 0.02 of peak utilisation against the LP; measured
  (float32, x-only) ≤ 1e-5, because z is a kink of the objective
  (`experiments/seed002_traction_compare.py --parity`, `tests/test_slipmin.py`).
* Bounds as in `allocator` level 0/1: lb > ub → torque fixed to clip(0, ub, lb)
  (BOUNDS_CONFLICT); the power interval is clipped into the box's range (POWER_RELAXED).
  **Decision:** a box (power interval) narrower than 1e-5 (scaled) is widened to 1e-5 around
  its centre so that the interior-point method always has an interior (≤ 0.25 mN·m).

**Solver** (`solve_slipmin`, differentiable, fixed work). A primal-dual interior-point
method (Mehrotra predictor–corrector, infeasible start) with a fixed number of iterations
(`iterations`, default 30) on the 9-variable problem above; each iteration solves the
11×11 reduced KKT system. The start has the torques nearest zero in the box and z above
every utilisation row there (a lifted wheel with a forced torque needs z ≫ 1). The barrier
is floored at `mu_min` (1e-10 in scaled units, i.e. a duality gap ≤ m·1e-10; float32
against the exact QP, x-only, 400 random problems of `allocation.cases` with random demand,
μ, F_z: worst torque gap 7e-6 N·m (test set, seed 5); on the experiment's set (seed 0) 7.5e-4
N·m on 399 and 10.6 N·m on 1 that is flagged FAILED (`--parity 400`); an earlier
formulation gave 6.7e-4 / 3.4e-3 / 0.016 N·m for floors 1e-10 / 1e-9 / 1e-8). (An
unreduced, row-scaled KKT system was tried for float32 robustness and diverged on 64 of
300 problems; the reduced one is kept.)
The iterations are not differentiated; one final Newton step on the
barrier KKT conditions at the floor is (implicit differentiation of the central-path point:
dx/dθ = −K⁻¹ ∂F/∂θ). **Decision:** an IPM rather than active-set enumeration as in
`allocation/solver.py`: with 23 (x-only) or 51 (combined) inequality rows and 3 degrees of
freedom the vertex enumeration is 448+ candidates and degenerate ties are common (min-max
optima are faces); the regularised barrier point is unique, continuous and of fixed work.
Exact reference: `solve_slipmin_exact` (qpsolvers/DAQP in float64, the same QP; with
`weight=0` the pure LP).

Status bits are those of `AllocStatus` (so `simulate`'s flags read them alike) plus
FORCE_RELAXED = 32. Bad input: μ ≤ 0, F_z < 0 or a non-finite value → INVALID_INPUT and zero
torques inside jit; `build_slipmin_problem` raises `UserError` on concrete bad values.

Why this file is long: the problem, its standard form, the interior-point solver, its
differentiated step and the two exact references (host, and inside jit as a callback) are one
formulation; splitting them would spread the scaling decisions over several files.
"""

from __future__ import annotations

import enum
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from tvsjax._errors import UserError
from tvsjax._numerics import all_finite
from tvsjax.allocation.problem import (
    FORCE_SCALE,
    TORQUE_SCALE,
    AllocationProblem,
    AllocationResult,
)
from tvsjax.allocation.solver import yaw_range

__all__ = [
    "SlipMinConfig",
    "SlipMinProblem",
    "SlipMinResult",
    "SlipMinStatus",
    "build_slipmin_problem",
    "demand_within_reach",
    "force_range",
    "slipmin_exact_callback",
    "solve_slipmin",
    "solve_slipmin_exact",
    "utilisation",
]

COMBINED_ANGLES = (0.0, math.pi / 8, math.pi / 4, 3 * math.pi / 8, math.pi / 2)
"""Facet angles θ_k of the combined-utilisation polygon (module docstring)."""
_MIN_WIDTH = 1e-5
_CAP_FLOOR = 1.0
"""N: capacities below this (an unloaded wheel) are floored, so utilisation stays finite."""


class SlipMinStatus(enum.IntFlag):
    """Status bits; 1-16 as `AllocStatus`, plus FORCE_RELAXED."""

    OPTIMAL = 0
    YAW_RELAXED = 1
    POWER_RELAXED = 2
    BOUNDS_CONFLICT = 4
    FAILED = 8
    INVALID_INPUT = 16
    FORCE_RELAXED = 32


class SlipMinConfig(eqx.Module):
    """Settings of the slip-minimisation allocator.

    Attributes:
        weight: ε, torque regularisation (array leaf, tunable, > 0 for `solve_slipmin`).
        force_penalty, yaw_penalty: ρ_F, ρ_M, exact L1 penalties of the elastic force and yaw
            equalities, scaled units (array leaves; ρ_M = 0 frees the yaw moment).
        combined: False: |F_x|/(μF_z); True: |F|/(μF_z) with the polygon (static).
        iterations: interior-point iterations (static).
        mu_min: barrier floor, scaled units (static).
        tol: residual tolerance for FAILED, scaled units (static).
        relax_tol: elastic residual (scaled) above which FORCE/YAW_RELAXED is reported (static).
    """

    weight: ArrayLike = 1e-2
    force_penalty: ArrayLike = 2.0
    yaw_penalty: ArrayLike = 5.0
    combined: bool = eqx.field(static=True, default=False)
    iterations: int = eqx.field(static=True, default=30)
    mu_min: float = eqx.field(static=True, default=1e-10)
    tol: float = eqx.field(static=True, default=1e-3)
    relax_tol: float = eqx.field(static=True, default=1e-3)

    def __check_init__(self):
        for name in ("weight", "force_penalty", "yaw_penalty"):
            v = getattr(self, name)
            if isinstance(v, jax.core.Tracer):
                continue
            v = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise UserError(f"SlipMinConfig.{name} must be finite and >= 0, got {v}")
        if self.iterations < 1:
            raise UserError(f"SlipMinConfig.iterations must be >= 1, got {self.iterations}")

    @classmethod
    def closed_loop(cls, **overrides) -> SlipMinConfig:
        """The settings of slip-min as the controller's allocator (`simulate.SimConfig.slipmin`):
        ρ_F = 10, ρ_M = 25 (yaw before force as in the defaults, same ratio 2.5).

        **Decision** (measured): in the closed loop the demand is brought within reach
        (`demand_within_reach`) but sits at PER's maximal force whenever the pedal asks for
        more, where the utilisation price of the last newtons exceeds ρ_F = 2: on a 10 m/s
        constant-velocity turn (60° steering, 1.5 s) slip-min with 2/5 relaxed the force and
        the car slowed to 8.28 m/s (PER's LP: 9.56 m/s) with the driver at 96 % pedal; with
        10/25 it held 9.56 m/s with no relaxed step and the same yaw tracking. The cost is
        float32 accuracy where the force is still relaxed: on 400 random problems with the
        demand within reach, worst torque gap against the exact QP 0.013 N·m (seed 5) and
        2.0 N·m on 1 unflagged problem of 400 (seed 0), against 9e-5 / 4e-5 N·m with 2/5
        (which relaxed the force on 340 of 400)."""
        kw = {"force_penalty": 10.0, "yaw_penalty": 25.0}
        kw.update(overrides)
        return cls(**kw)


class SlipMinProblem(eqx.Module):
    """One slip-minimisation problem (one vehicle; leading batch axes under vmap).

    Attributes (shapes (4,) per motor, () otherwise; wheel order FL, FR, RL, RR):
        base: the TVS_SPEC 7 `AllocationProblem` (bounds, yaw row, power row).
        force: demanded longitudinal force Σ C_T2F,i T_i, N (signed, > 0 forward).
        cap: μ_i F_z,i, N, the capacity the utilisation is measured against.
        fy: lateral force estimate F_y,i, N (used by the combined variant only).
        valid_input: () bool, False when μ ≤ 0, F_z < 0 or non-finite data were given.
    """

    base: AllocationProblem
    force: Array
    cap: Array
    fy: Array
    valid_input: Array


class SlipMinResult(eqx.Module):
    """Output of `solve_slipmin` for one problem.

    torque (4,) N·m; util_max () the peak utilisation z (x-only, or the polygon's combined
    value); util (4,) each wheel's utilisation |C T|/cap (x-only) or |F|/cap (combined, exact
    circle); force () Σ C T, N; yaw_acc () A_eq·T + Σ yF_y/J, rad/s²; power () W;
    force_residual () N and yaw_residual () rad/s² (achieved − demanded); status () int32
    `SlipMinStatus`; valid () bool.
    """

    torque: Array
    util_max: Array
    util: Array
    force: Array
    yaw_acc: Array
    power: Array
    force_residual: Array
    yaw_residual: Array
    status: Array
    valid: Array


def build_slipmin_problem(
    base: AllocationProblem, *, force: ArrayLike, mu: ArrayLike, fz: ArrayLike,
    fy: ArrayLike = 0.0,
) -> SlipMinProblem:
    """Slip-minimisation problem on top of PER's allocation problem (one vehicle).

    Args:
        base: `allocator.build_problem(...)` (same bounds, yaw and power rows, TVS_SPEC 7).
        force: demanded Σ C_T2F T, N.
        mu: friction estimate μ_i, scalar or (4,), > 0.
        fz: normal-load estimate F_z,i (4,), N, ≥ 0 (0 = lifted wheel; floored at 1 N).
        fy: lateral force estimate (4,), N (combined variant).

    Raises `UserError` for concrete μ ≤ 0 or F_z < 0 (inside jit: INVALID_INPUT status).
    """
    mu = jnp.broadcast_to(jnp.asarray(mu, dtype=base.lb.dtype), (4,))
    fz = jnp.broadcast_to(jnp.asarray(fz, dtype=base.lb.dtype), (4,))
    fy = jnp.broadcast_to(jnp.asarray(fy, dtype=base.lb.dtype), (4,))
    force = jnp.asarray(force, dtype=base.lb.dtype)
    if not isinstance(mu, jax.core.Tracer) and np.any(np.asarray(mu) <= 0):
        raise UserError(f"slip-min allocation: friction mu must be > 0 on every wheel, got "
                        f"{np.asarray(mu)}; give a positive friction estimate")
    if not isinstance(fz, jax.core.Tracer) and np.any(np.asarray(fz) < 0):
        raise UserError(f"slip-min allocation: normal load fz must be >= 0 N, got "
                        f"{np.asarray(fz)}; loads are compressive (0 = lifted wheel)")
    ok = jnp.all(mu > 0) & jnp.all(fz >= 0)
    ok = ok & jnp.all(jnp.isfinite(mu)) & jnp.all(jnp.isfinite(fz)) & jnp.isfinite(force)
    cap = jnp.maximum(mu * fz, _CAP_FLOOR)
    return SlipMinProblem(base=base, force=force, cap=cap, fy=fy, valid_input=ok)


def force_range(base: AllocationProblem) -> Array:
    """[F_min, F_max] (2,) N: the longitudinal force Σ C_T2F,i T_i reachable over the bounds
    and the power row alone (no yaw equality), exact and closed form: `allocator.yaw_range`
    (a continuous knapsack solved by its dual) with the force row in place of the yaw row."""
    q = eqx.tree_at(lambda p: (p.a_eq, p.yaw_offset), base,
                    (base.c_t2f, jnp.zeros_like(base.yaw_offset)))
    return yaw_range(q)


def demand_within_reach(problem: SlipMinProblem, per: AllocationResult,
                        margin: float = 2e-3, free_yaw: ArrayLike = False) -> SlipMinProblem:
    """PER's lexicographic order (TVS_SPEC 7) before slip minimisation: the yaw target is
    replaced by the one PER's allocator reached for (`per.yaw_target`, level 2: the reachable
    value closest to u), and the demanded force is clipped to PER's maximal force at that yaw
    (`per.force`, level 3), shrunk by `margin` (the regularised LP's force gap is ≤ 0.19 %).

    `per` = `allocator.solve(problem.base)`. The clipped demand is feasible; it is met exactly
    where its multiplier is below the penalties (with the default ρ_F = 2, slip-min may still
    give up the last part of a maximal-force demand when that part costs more than twice the
    unbounded price in peak utilisation: measured 1267 N instead of 1411 N in
    `tests/test_slipmin.py`; ρ_F = 20 meets it, but larger penalties cost float32 accuracy on
    relaxed problems, see the module docstring).

    `free_yaw` (bool, may be traced): the variant without a yaw controller (yaw penalty 0);
    the force demand is then clipped to the largest force over the bounds and power alone
    (`force_range`), not to PER's at its yaw target, which would keep PER's yaw priority in
    the force budget.
    """
    b = problem.base
    f_max = per.force * (1.0 - margin)
    f_rng = force_range(b)
    f_free = jnp.where(b.direction > 0, f_rng[1], f_rng[0]) * (1.0 - margin)
    f_max = jnp.where(jnp.asarray(free_yaw), f_free, f_max)
    force = jnp.where(b.direction > 0, jnp.minimum(problem.force, f_max),
                      jnp.maximum(problem.force, f_max))
    base = eqx.tree_at(lambda q: q.b_eq, b, per.yaw_target - b.yaw_offset)
    return eqx.tree_at(lambda q: (q.base, q.force), problem, (base, force))


# ---------------------------------------------------------------------------------------------
# The QP in standard form (scaled): min ½xᵀHx + qᵀx  s.t. E x = e, G x ≤ h.


class _QP(eqx.Module):
    H: Array  # (n,) diagonal
    q: Array
    E: Array
    e: Array
    G: Array
    h: Array
    ya: Array
    pa: Array
    lb: Array  # resolved, widened box (scaled)
    ub: Array
    status: Array


def _angles(combined: bool):
    return COMBINED_ANGLES if combined else (0.0,)


def _qp(prob: SlipMinProblem, cfg: SlipMinConfig) -> _QP:
    """Scaled standard-form data. Variables x = (t0..t3, z, f⁺, f⁻, m⁺, m⁻)."""
    b = prob.base
    dt = b.lb.dtype
    sg = jax.lax.stop_gradient
    ts = TORQUE_SCALE
    ya = sg(jnp.max(jnp.abs(b.a_eq)) * ts)
    ya = jnp.where(ya > 0, ya, 1.0)
    pa = sg(jnp.max(jnp.abs(b.p_coef)) * ts)
    pa = jnp.where(pa > 0, pa, 1.0)
    lb, ub = b.lb / ts, b.ub / ts
    conflict = lb > ub
    mid = jnp.clip(jnp.zeros_like(lb), ub, lb)
    lb = jnp.where(conflict, mid, lb)
    ub = jnp.where(conflict, mid, ub)
    c = b.c_t2f * (ts / FORCE_SCALE)
    a = b.a_eq * (ts / ya)
    p = b.p_coef * (ts / pa)
    # widen degenerate boxes (module docstring)
    cen, wid = 0.5 * (lb + ub), jnp.maximum(ub - lb, _MIN_WIDTH)
    lb, ub = cen - 0.5 * wid, cen + 0.5 * wid
    rlo = jnp.sum(jnp.minimum(p * lb, p * ub))
    rhi = jnp.sum(jnp.maximum(p * lb, p * ub))
    plo_in, phi_in = b.p_lo / pa, b.p_hi / pa
    empty = plo_in > phi_in
    pm = 0.5 * (plo_in + phi_in)
    plo_in = jnp.where(empty, pm, plo_in)
    phi_in = jnp.where(empty, pm, phi_in)
    plo = jnp.clip(plo_in, rlo, rhi)
    phi = jnp.clip(phi_in, rlo, rhi)
    pow_relaxed = empty | (plo_in > rhi + 1e-5) | (phi_in < rlo - 1e-5)
    pcen = 0.5 * (plo + phi)
    # keep the widened interval inside the box range where possible
    pw = jnp.maximum(phi - plo, _MIN_WIDTH)
    plo, phi = pcen - 0.5 * pw, pcen + 0.5 * pw
    cap = prob.cap / FORCE_SCALE
    # a tire cannot carry more lateral force than its capacity: |F_y| is clipped to 0.99 cap
    # (else z is fixed by one wheel's lateral estimate and the problem degenerates)
    fy = jnp.minimum(jnp.abs(prob.fy), 0.99 * prob.cap) / FORCE_SCALE

    z4 = jnp.zeros(4, dt)
    eye = jnp.eye(4, dtype=dt)
    rows, rhs = [], []

    def row(tpart, zc=0.0, el=(0.0, 0.0, 0.0, 0.0)):
        return jnp.concatenate([tpart, jnp.asarray([zc], dt), jnp.asarray(el, dt)])

    for i in range(4):
        rows.append(row(eye[i]))
        rhs.append(ub[i])
        rows.append(row(-eye[i]))
        rhs.append(-lb[i])
    rows.append(row(p))
    rhs.append(phi)
    rows.append(row(-p))
    rhs.append(-plo)
    # utilisation rows divided by cap_i (same constraints, rows of O(1) in z)
    for th in _angles(cfg.combined):
        ct, st = math.cos(th), math.sin(th)
        for i in range(4):
            if ct > 1e-12:
                for sgn in (1.0, -1.0):
                    rows.append(jnp.concatenate([sgn * ct * (c[i] / cap[i]) * eye[i],
                                                 -jnp.ones((1,), dt), jnp.zeros(4, dt)]))
                    rhs.append(-st * fy[i] / cap[i])
            else:
                rows.append(jnp.concatenate([z4, -jnp.ones((1,), dt), jnp.zeros(4, dt)]))
                rhs.append(-fy[i] / cap[i])
    for j in range(5):  # z, f+, f-, m+, m- >= 0
        v = jnp.zeros(9, dt).at[4 + j].set(-1.0)
        rows.append(v)
        rhs.append(jnp.zeros((), dt))
    G = jnp.stack(rows)
    h = jnp.stack([jnp.asarray(x, dt) for x in rhs])
    E = jnp.stack([
        jnp.concatenate([c, jnp.asarray([0.0, -1.0, 1.0, 0.0, 0.0], dt)]),
        jnp.concatenate([a, jnp.asarray([0.0, 0.0, 0.0, -1.0, 1.0], dt)]),
    ])
    e = jnp.stack([prob.force / FORCE_SCALE, b.b_eq / ya])
    eps = jnp.asarray(cfg.weight, dt)
    H = jnp.concatenate([jnp.full((4,), 1.0, dt) * eps, jnp.full((5,), 1e-6, dt)])
    rf = jnp.asarray(cfg.force_penalty, dt)
    rm = jnp.asarray(cfg.yaw_penalty, dt)
    # z weighted by the total capacity (scaled): the force row's multiplier is then 1 in the
    # unbounded case, whatever the capacity, so the penalties mean the same for every problem
    q = jnp.concatenate([z4, jnp.sum(cap)[None], jnp.stack([rf, rf, rm, rm])])
    status = (jnp.where(pow_relaxed, int(SlipMinStatus.POWER_RELAXED), 0)
              | jnp.where(jnp.any(conflict), int(SlipMinStatus.BOUNDS_CONFLICT), 0))
    return _QP(H=H, q=q, E=E, e=e, G=G, h=h, ya=ya, pa=pa, lb=lb, ub=ub, status=status)


def _newton_dir(qp: _QP, x, nu, lam, s, sigma_mu, corr=None):
    """Reduced-KKT Newton direction (dx, dν, dλ, ds) for the perturbed KKT conditions."""
    n = x.shape[0]
    r_d = qp.H * x + qp.q + qp.E.T @ nu + qp.G.T @ lam
    r_e = qp.E @ x - qp.e
    r_i = qp.G @ x + s - qp.h
    r_c = s * lam - sigma_mu
    if corr is not None:
        r_c = r_c + corr
    w = lam / s
    K11 = jnp.diag(qp.H) + qp.G.T @ (w[:, None] * qp.G)
    K = jnp.block([[K11, qp.E.T], [qp.E, jnp.zeros((2, 2), x.dtype)]])
    rhs1 = -r_d - qp.G.T @ ((lam * r_i - r_c) / s)
    sol = jnp.linalg.solve(K, jnp.concatenate([rhs1, -r_e]))
    dx, dnu = sol[:n], sol[n:]
    ds = -r_i - qp.G @ dx
    dlam = -(r_c + lam * ds) / s
    return dx, dnu, dlam, ds


def _max_step(v, dv):
    neg = dv < 0
    ratio = jnp.where(neg, -v / jnp.where(neg, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def _ipm(qp: _QP, iterations: int, mu_min: float):
    n, m = qp.H.shape[0], qp.h.shape[0]
    dt = qp.H.dtype
    # start: torques nearest zero in the box, z above every utilisation row's need there
    t0 = jnp.clip(jnp.zeros(4, dt), qp.lb, qp.ub)
    x = jnp.zeros(n, dt).at[:4].set(t0)
    need = jnp.max(qp.G[:, :4] @ t0 - qp.h)  # rows' violation at z = 0 (utilisation rows)
    x = x.at[4].set(1.0 + jnp.maximum(need, 0.0))
    nu = jnp.zeros(2, dt)
    s = jnp.maximum(qp.h - qp.G @ x, 1.0)
    lam = jnp.ones(m, dt)

    def body(_, carry):
        x, nu, lam, s = carry
        mu = jnp.dot(s, lam) / m
        # predictor (affine)
        dx, dnu, dlam, ds = _newton_dir(qp, x, nu, lam, s, 0.0)
        a_p = _max_step(s, ds)
        a_d = _max_step(lam, dlam)
        mu_aff = jnp.dot(s + a_p * ds, lam + a_d * dlam) / m
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-30)) ** 3, 0.0, 1.0)
        target = jnp.maximum(sigma * mu, mu_min)
        dx, dnu, dlam, ds = _newton_dir(qp, x, nu, lam, s, target, corr=ds * dlam)
        a_p = 0.99 * _max_step(s, ds)
        a_d = 0.99 * _max_step(lam, dlam)
        a = jnp.minimum(a_p, a_d)
        x, nu, lam, s = x + a * dx, nu + a * dnu, lam + a * dlam, s + a * ds
        s = jnp.maximum(s, 1e-30)
        lam = jnp.maximum(lam, 1e-30)
        return x, nu, lam, s

    return jax.lax.fori_loop(0, iterations, body, (x, nu, lam, s))


def _safe(prob: SlipMinProblem):
    leaves = jax.tree_util.tree_leaves(prob)
    fin = all_finite(leaves)
    ok = fin & prob.valid_input
    dt = prob.base.lb.dtype
    benign = SlipMinProblem(
        base=AllocationProblem(
            lb=-jnp.ones(4, dt), ub=jnp.ones(4, dt), c_t2f=jnp.full(4, 30.0, dt),
            direction=jnp.ones((), dt), a_eq=jnp.asarray([1.0, -1.0, 1.0, -1.0], dt),
            b_eq=jnp.zeros((), dt), yaw_offset=jnp.zeros((), dt), p_coef=jnp.ones(4, dt),
            p_lo=-jnp.ones((), dt), p_hi=jnp.ones((), dt), t_prev=jnp.zeros(4, dt)),
        force=jnp.zeros((), dt), cap=jnp.full(4, 1000.0, dt), fy=jnp.zeros(4, dt),
        valid_input=jnp.asarray(True))
    safe = jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, jnp.asarray(y, x.dtype)),
                                  prob, benign)
    return safe, ok


def utilisation(prob: SlipMinProblem, torque: ArrayLike, combined: bool = False) -> Array:
    """Per-wheel utilisation (4,): |C T|/cap, or √((C T)² + F_y²)/cap (exact circle)."""
    fx = prob.base.c_t2f * jnp.asarray(torque)
    if combined:
        return jnp.sqrt(fx * fx + prob.fy * prob.fy) / prob.cap
    return jnp.abs(fx) / prob.cap


def solve_slipmin(problem: SlipMinProblem, config: SlipMinConfig | None = None) -> SlipMinResult:
    """Differentiable slip-minimisation allocation for ONE vehicle (module docstring).

    jit/vmap compatible, fixed work; gradients with respect to every array of `problem` and
    the array leaves of `config`, through one differentiated Newton step at the barrier floor.
    Torques are clipped into the (level-0 resolved) bounds; never NaN (INVALID_INPUT → zeros).
    """
    if config is None:
        config = SlipMinConfig()
    prob, ok_in = _safe(problem)
    qp = _qp(prob, config)
    sg = jax.lax.stop_gradient
    qp_s = jax.tree_util.tree_map(sg, qp)
    x, nu, lam, s = _ipm(qp_s, config.iterations, config.mu_min)
    x, nu, lam, s = (sg(v) for v in (x, nu, lam, s))
    m = qp.h.shape[0]
    mu = sg(jnp.maximum(jnp.dot(s, lam) / m, config.mu_min))
    # the differentiated step (its value is the converged point up to rounding)
    dx, _, _, _ = _newton_dir(qp, x, nu, lam, s, mu)
    x = x + dx
    t = x[:4]
    b = prob.base
    t = jnp.clip(t, qp.lb, qp.ub)
    torque = t * TORQUE_SCALE
    res_eq = qp.E[:, :4] @ t - qp.e  # without elastic parts
    ineq = qp.G @ x - qp.h
    viol = jnp.max(jnp.maximum(ineq, 0.0))
    finite = jnp.all(jnp.isfinite(x))
    gap = jnp.dot(s, lam)
    converged = finite & (viol <= config.tol) & (gap <= config.tol)
    force_rel = jnp.abs(res_eq[0]) > config.relax_tol
    yaw_rel = (jnp.abs(res_eq[1]) > config.relax_tol) & (jnp.asarray(config.yaw_penalty) > 0)
    status = (qp.status
              | jnp.where(force_rel, int(SlipMinStatus.FORCE_RELAXED), 0)
              | jnp.where(yaw_rel, int(SlipMinStatus.YAW_RELAXED), 0)
              | jnp.where(converged, 0, int(SlipMinStatus.FAILED)))
    status = jnp.where(ok_in, status, int(SlipMinStatus.INVALID_INPUT)).astype(jnp.int32)
    good = ok_in & finite
    torque = jnp.where(good, torque, 0.0)
    force = jnp.dot(b.c_t2f, torque)
    yaw = jnp.dot(b.a_eq, torque) + b.yaw_offset
    util = utilisation(prob, torque, config.combined)
    zmax = jnp.where(good, x[4], 0.0)
    return SlipMinResult(
        torque=torque, util_max=zmax, util=jnp.where(good, util, 0.0), force=force,
        yaw_acc=yaw, power=jnp.dot(b.p_coef, torque),
        force_residual=jnp.where(good, force - prob.force, 0.0),
        yaw_residual=jnp.where(good, yaw - (b.b_eq + b.yaw_offset), 0.0),
        status=status, valid=converged & ok_in,
    )


def solve_slipmin_exact(problem: SlipMinProblem, config: SlipMinConfig | None = None,
                        solver: str = "daqp") -> dict[str, np.ndarray]:
    """Exact reference on the host: the same scaled QP (or LP with `config.weight` = 0) in
    float64 through qpsolvers, one problem at a time (a leading batch axis or none).

    The problem data (`_qp`) are formed by the same JAX code in float64 when x64 is on (the
    standard form is not a second implementation of the bounds logic, but the solve is
    independent). Returns a dict of arrays: torque (…, 4) N·m, util_max (…) z, found (…) bool.
    """
    import qpsolvers

    if config is None:
        config = SlipMinConfig()
    batched = np.ndim(problem.force) == 1
    probs = problem if batched else jax.tree_util.tree_map(lambda x: x[None], problem)
    qps = jax.vmap(lambda p: _qp(p, config))(probs)
    H, q, E, e, G, h = (np.array(v, dtype=np.float64)  # writable copies (DAQP needs them)
                        for v in (qps.H, qps.q, qps.E, qps.e, qps.G, qps.h))
    nb = H.shape[0]
    tq = np.zeros((nb, 4))
    zz = np.zeros(nb)
    found = np.zeros(nb, dtype=bool)
    for k in range(nb):
        # LP (weight 0): DAQP's LP mode, P = 0; otherwise the same diagonal Hessian
        P = np.diag(H[k]) if np.any(np.asarray(config.weight) != 0) else np.zeros((9, 9))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                x = qpsolvers.solve_qp(P, q[k].copy(), G[k].copy(), h[k].copy(), E[k].copy(),
                                       e[k].copy(), solver=solver)
            except Exception:  # a backend failure is reported through `found`
                x = None
        if x is not None and np.all(np.isfinite(x)):
            found[k] = True
            tq[k] = x[:4] * TORQUE_SCALE
            zz[k] = x[4]
    out = {"torque": tq, "util_max": zz, "found": found}
    if not batched:
        out = {k: v[0] for k, v in out.items()}
    return out


def _exact_qp(H, q, G, h, E, e, lp: bool, solver: str):
    """One scaled QP (or LP) in float64 through qpsolvers; None when the backend fails."""
    import qpsolvers

    P = np.zeros((H.size, H.size)) if lp else np.diag(H)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            x = qpsolvers.solve_qp(P, q.copy(), G.copy(), h.copy(), E.copy(), e.copy(),
                                   solver=solver)
        except Exception:  # a backend failure is reported as not found
            return None
    return x if x is not None and np.all(np.isfinite(x)) else None


def slipmin_exact_callback(problem: SlipMinProblem, config: SlipMinConfig | None = None,
                           solver: str = "daqp") -> SlipMinResult:
    """The exact slip-min allocation inside jit (validation runs of the closed loop).

    The standard-form data of `_qp` are formed in JAX (working precision, the same code as
    `solve_slipmin`), the QP (`config.weight` > 0) or LP (= 0) is solved on the host in float64
    by qpsolvers (`jax.pure_callback`, vmappable with vmap_method="broadcast_all"), and the
    result is cast back. Not differentiable. A backend failure gives zero torques and FAILED.
    """
    if config is None:
        config = SlipMinConfig()
    prob, ok_in = _safe(problem)
    qp = _qp(prob, config)
    dt = qp.H.dtype
    lp = (not isinstance(config.weight, jax.core.Tracer)
          and not np.any(np.asarray(config.weight) != 0))
    arrs = [jax.lax.stop_gradient(v) for v in (qp.H, qp.q, qp.G, qp.h, qp.E, qp.e)]
    ndims = (1, 1, 2, 1, 2, 1)

    def host(*xs):
        batch = xs[0].shape[:-1]
        n = int(np.prod(batch)) if batch else 1
        flat = [np.broadcast_to(np.asarray(x, np.float64), batch + x.shape[len(batch):])
                .reshape((n,) + x.shape[len(batch):]) for x in xs]
        assert all(f.ndim == k + 1 for f, k in zip(flat, ndims, strict=True))
        xo = np.zeros((n, 9))
        found = np.zeros(n, dtype=bool)
        for k in range(n):
            x = _exact_qp(*(f[k] for f in flat), lp=lp, solver=solver)
            if x is not None:
                xo[k], found[k] = x, True
        return xo.reshape(batch + (9,)).astype(dt), found.reshape(batch)

    x, found = jax.pure_callback(
        host, (jax.ShapeDtypeStruct((9,), dt), jax.ShapeDtypeStruct((), jnp.bool_)),
        *arrs, vmap_method="broadcast_all")
    t = jnp.clip(x[:4], qp.lb, qp.ub)
    b = prob.base
    good = ok_in & found
    torque = jnp.where(good, t * TORQUE_SCALE, 0.0)
    res_eq = qp.E[:, :4] @ t - qp.e
    force_rel = jnp.abs(res_eq[0]) > config.relax_tol
    yaw_rel = (jnp.abs(res_eq[1]) > config.relax_tol) & (jnp.asarray(config.yaw_penalty) > 0)
    status = (qp.status
              | jnp.where(force_rel, int(SlipMinStatus.FORCE_RELAXED), 0)
              | jnp.where(yaw_rel, int(SlipMinStatus.YAW_RELAXED), 0)
              | jnp.where(found, 0, int(SlipMinStatus.FAILED)))
    status = jnp.where(ok_in, status, int(SlipMinStatus.INVALID_INPUT)).astype(jnp.int32)
    force = jnp.dot(b.c_t2f, torque)
    yaw = jnp.dot(b.a_eq, torque) + b.yaw_offset
    util = utilisation(prob, torque, config.combined)
    return SlipMinResult(
        torque=torque, util_max=jnp.where(good, x[4], 0.0), util=jnp.where(good, util, 0.0),
        force=force, yaw_acc=yaw, power=jnp.dot(b.p_coef, torque),
        force_residual=jnp.where(good, force - prob.force, 0.0),
        yaw_residual=jnp.where(good, yaw - (b.b_eq + b.yaw_offset), 0.0),
        status=status, valid=good)
