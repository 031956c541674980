"""The allocation problem of TVS_SPEC 7 for ONE vehicle: constants, status flags, the problem and
result pytrees, and `build_problem` (the controller's quantities -> problem data).

The problem, its lexicographic priority levels and the solver decisions are documented on the
public face, `tvsjax.allocator`.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "AllocStatus",
    "AllocationProblem",
    "AllocationResult",
    "AllocatorConfig",
    "FORCE_SCALE",
    "OMEGA_REGEN_MIN",
    "TORQUE_SCALE",
    "build_problem",
    "battery_power",
    "power_slopes",
    "POWER_ROWS",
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
        p_coef_neg: None for PER's linear power row (TVS_SPEC 7, the `per22` row: Σ T ω/η for
            every sign of T). For the loss-aware row (issue 10), the slopes for T < 0, W per
            N·m, while `p_coef` holds those for T > 0: the row is then the battery power
            Σ max(p_coef,i·T_i, p_coef_neg,i·T_i) (`battery_power`), piecewise linear and
            convex in T. Whether it is None is part of the pytree structure, so the solver
            chooses its code path statically.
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
    p_coef_neg: Array | None = None


POWER_ROWS = ("per22", "loss_aware")
"""Forms of the power row: PER's Σ T ω/η (`per22`) and the loss-aware battery power."""

ORTHANT = "tvsjax.allocator.orthant"
"""The `checkpoint_name` (an identity) the loss-aware solve gives its sign orthant (4 booleans,
stop-gradient data): a `jax.checkpoint` policy that saves this name stores the choice, and the
recomputation in reverse mode then leaves out what made it (stage A, the levels and the dual
bisection, `_dual_orthant`; `simulate.SAVE_SUBSTEPS`, `simulate.SAVE_ORTHANT`)."""


def power_slopes(omega_m: ArrayLike, eta_m: ArrayLike):
    """Loss-aware power-row slopes (s⁺, s⁻), W per N·m, for T > 0 and T < 0 (issue 10).

    Battery power of one motor: mechanical power T·ω divided by η_m while it drives (T·ω > 0)
    and multiplied by η_m while it regenerates (T·ω < 0), i.e. P(T) = max(s⁺T, s⁻T) with
    s⁺ = ω/η, s⁻ = ω·η for ω ≥ 0 and s⁺ = ω·η, s⁻ = ω/η for ω < 0; s⁺ ≥ s⁻, so P is convex
    and monotone in T. (TVS_SPEC 7, note on the power row.)
    """
    omega_m = jnp.asarray(omega_m)
    eta = jnp.asarray(eta_m)
    fwd = omega_m >= 0
    return jnp.where(fwd, omega_m / eta, omega_m * eta), jnp.where(fwd, omega_m * eta,
                                                                    omega_m / eta)


def battery_power(problem: AllocationProblem, torque: ArrayLike) -> Array:
    """The power row of `problem` at `torque`, W: Σ p_coef·T (PER's row) or, with the
    loss-aware row, Σ max(p_coef·T, p_coef_neg·T) (one vehicle; vmap for batches)."""
    t = jnp.asarray(torque)
    if problem.p_coef_neg is None:
        return jnp.sum(problem.p_coef * t, axis=-1)
    return jnp.sum(jnp.maximum(problem.p_coef * t, problem.p_coef_neg * t), axis=-1)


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
    power_row: str = "per22",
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
        power_row: "per22" (default): PER's Σ T_i ω_m,i / η_m (regenerated power credited
            with a gain of 1/η_m², TVS_SPEC 7 note); "loss_aware": the battery power,
            T·ω/η_m while driving and T·ω·η_m while regenerating (`power_slopes`).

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
    if power_row not in POWER_ROWS:
        raise ValueError(f"power_row must be one of {POWER_ROWS}, got {power_row!r}")
    if power_row == "per22":
        p_coef = jnp.broadcast_to(omega_m / jnp.asarray(eta_m), (4,))
        p_neg = None
    else:
        s_pos, s_neg = power_slopes(omega_m, eta_m)
        p_coef = jnp.broadcast_to(s_pos, (4,))
        p_neg = jnp.broadcast_to(s_neg, (4,))
    p_lo = jnp.where(braking, d * p_regen, -jnp.asarray(p_regen))
    p_hi = jnp.where(braking, 0.0, d * p_batt)
    dt = jnp.result_type(lb, ub, a_eq, p_coef)
    f = lambda x: jnp.asarray(x, dt)
    return AllocationProblem(
        lb=f(lb), ub=f(ub), c_t2f=f(c_t2f), direction=f(direction), a_eq=f(a_eq),
        b_eq=f(b_eq), yaw_offset=f(yaw_offset), p_coef=f(p_coef), p_lo=f(p_lo), p_hi=f(p_hi),
        t_prev=f(jnp.broadcast_to(jnp.asarray(t_prev), (4,))),
        p_coef_neg=None if p_neg is None else f(p_neg),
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
        power: () the power row at the torques, W (Σ T_i ω_m,i / η_m, or the battery power
            for the loss-aware row, `battery_power`).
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
