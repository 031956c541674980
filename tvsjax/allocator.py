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
  **Decision:** a target within 16 ulp of the row's magnitudes of a range end counts as at that
  end (value and derivative: the end's face is fixed). The controller's anti-windup clamp sends
  exactly a⁺ or a⁻ while it is active, computed along another arithmetic path, so without this
  rounding chose the side, and with it the derivative (forward and reverse mode disagreed).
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

**The loss-aware power row** (issue 10, `build_problem(..., power_row="loss_aware")`). PER's
row Σ T ω/η credits regenerated power with a gain of 1/η² (TVS_SPEC 7 note); with nearly equal
force per watt on both axles the LP then regenerates on one axle to drive the other ("fights"):
at 9 m/s part throttle on a straight road the PER22 car draws 6.7 kW with TV against 1.2 kW
without, every torque changing sign every step. The loss-aware row is the battery power,
Σ max(s⁺T, s⁻T) with s⁺ = ω/η (driving) and s⁻ = ω·η (regenerating): piecewise linear and
convex, linear on each sign orthant. The exact solver solves it exactly (split variables
T = T⁺ + T⁻, and all 16 orthants where the split would use both halves of a motor to meet the
regen floor). **Decision:** the differentiable solver solves the linear problem on ONE orthant
and differentiates that solve. The orthant is the sign pattern of its own power-free optimum
(stage A) where the power row is inactive there (then that is the optimum), and otherwise the
sign pattern of the Lagrangian minimiser at the power multiplier found by a fixed-work
bisection on the concave dual (`_dual_orthant`: 16 steps on log μ, each with an exact yaw
multiplier): where the battery limit binds, the optimum often regenerates on an inner wheel to
pay for the outer ones, an orthant the power-free optimum does not have. Measured against the
exact solver on 400 random problems (seed 12): max torque error 3.6e-4 N·m where the power row
binds (24 problems, 14 of them regenerating), and on the default tune job's held-out runs the
closed-loop objective of the differentiable and exact allocators differs by 0.003 (it was 1.40
with the power-free orthant, which yaw-relaxed 28 % of the steps the exact solver met). Not
covered: a binding regen FLOOR (P ≥ P_lo, a non-convex set) keeps the power-free orthant.
Cost: the bisection makes the loss-aware solve about 3× slower than with the power-free orthant
(4096 problems under `jit(vmap)` on this 2-core CPU, loaded: 68 ms against 21 ms; PER's row
8.4 ms); 10 steps gave the same torques on the test problems, 16 leave a margin. An
exact in-JAX enumeration of the kinked active sets (328 of them) matched the exact solver in
float64 but selected wrong candidates in float32 under `jit(vmap)` and was not kept.
`yaw_range` uses the exact
orthant-wise knapsack for this row.

Layout: the problem data and `build_problem` live in `tvsjax.allocation.problem`, the
differentiable solver in `tvsjax.allocation.solver`, the exact host solver in
`tvsjax.allocation.exact` and the random/sequential test problems in `tvsjax.allocation.cases`;
this module is their public face.
"""

from tvsjax.allocation.exact import ExactResult, exact_callback, solve_exact
from tvsjax.allocation.problem import (
    FORCE_SCALE,
    OMEGA_REGEN_MIN,
    ORTHANT,
    POWER_ROWS,
    TORQUE_SCALE,
    AllocationProblem,
    AllocationResult,
    AllocatorConfig,
    AllocStatus,
    battery_power,
    build_problem,
    power_slopes,
)
from tvsjax.allocation.solver import solve, yaw_range

__all__ = [
    "AllocStatus",
    "AllocationProblem",
    "AllocatorConfig",
    "AllocationResult",
    "ExactResult",
    "build_problem",
    "battery_power",
    "power_slopes",
    "POWER_ROWS",
    "ORTHANT",
    "solve",
    "yaw_range",
    "solve_exact",
    "exact_callback",
    "TORQUE_SCALE",
    "FORCE_SCALE",
    "OMEGA_REGEN_MIN",
]
