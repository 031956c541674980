r"""Gradient-based tuning of the PER22 controller through the closed loop (issues 5, 10).

The job: minimise a weighted objective of closed-loop KPIs against FIXED, job-stated targets
over a training set of scenarios with optax, by gradients through the whole simulation
(`tvsjax.simulate`, differentiable allocator); watch a held-out set; then validate the
baseline and the tuned controller with the EXACT allocator (qpsolvers) and give a verdict with
the held-out change per objective term.

This module is the public face; the work is in `tvsjax.tuning`, one file per step of a job:
`spec` (the TOML job and its validation), `objective` (the terms, their units, default weights
and why; the reference vehicle; CVaR), `step` (θ transform, loss, the compiled step including
the optax update: one program, or a forward and a backward program), `checkpoint` (equinox
leaves + append-only history), `validate` (whole-set evaluation, exact allocator), `report`
(figures, knot movement) and `loop` (`run`).

## Tunable parameters (`[tune.params]`)

| group | ControllerParams fields | default |
|---|---|---|
| `gains` | `p_gain`, `i_gain`, `t_gain` (P, I, T of TVS_SPEC 6) | on |
| `yaw_spline` | `yaw_rmax` (PER's table form of the yaw limit; knots fixed) | on |
| `yaw_friction` | `yaw_mu`, `yaw_c` (the friction form c·μ(V)·g/V, `controller.yaw_form`) | off |
| `ku` | `ku` (K_u of the yaw reference, TVS_SPEC 6) | on |
| `tire_scale` | `mu_factor_y`, `mu_factor_x` (the controller's tire-estimate scales) | off |
| `controller_tire` | the controller's tire fit: `tire.kx_coef`, `tire.mux_coef`, | off |
|  | `tire.muy_coef`, `tire.c_val`, `tire.r_coef` | |

**The yaw limit learns:** the hard clip r_ref = clip(r_des, ±r_max) has ∂/∂r_max = 0 wherever
it does not bind, so training uses the smooth saturation of `controller.saturate` with a
sharpness annealed from `tune.sharpness_start` to `tune.sharpness_end`; every evaluation
(held-out, validation) uses the hard clip. The default job starts from the `tvsjax` preset (the
loss-aware power row) and holds manoeuvres where the ceiling binds (high steer, low grip).
The controller's tire fit can also be fitted ALONE against vehicle data with
`vehicle_tire_data` and `fit_controller_tire` (`tvsjax.tiredata.vehicle`).
"""

from __future__ import annotations

from tvsjax import config as _config  # noqa: F401  (tests and notebooks use tune._config)
from tvsjax.devices import take_rows as take
from tvsjax.tiredata.vehicle import fit_controller_tire, vehicle_tire_data
from tvsjax.tuning.errors import CheckpointExists, Interrupted, NothingToResume
from tvsjax.tuning.loop import TuneResult, run
from tvsjax.tuning.objective import TERMS, cvar, scenario_objective, yaw_target
from tvsjax.tuning.report import controller_dict, knot_movement
from tvsjax.tuning.spec import (
    DEFAULT_GROUPS,
    DEFAULT_TOML,
    GROUPS,
    OBJECTIVE_DEFAULTS,
    TUNE_DEFAULTS,
    TuneSpec,
    default_spec,
    dump_spec,
    load_spec,
    parse_spec,
)
from tvsjax.tuning.step import (
    TRACES,
    apply_theta,
    init_theta,
    make_loss,
    make_optimizer,
    make_step,
    sharpness_at,
)
from tvsjax.tuning.validate import evaluate

_take = take  # the name earlier versions (and tests) use

__all__ = [
    "CheckpointExists", "DEFAULT_GROUPS", "DEFAULT_TOML", "GROUPS", "Interrupted",
    "NothingToResume", "OBJECTIVE_DEFAULTS", "TERMS", "TRACES", "TUNE_DEFAULTS", "TuneResult",
    "TuneSpec", "apply_theta", "controller_dict", "cvar", "default_spec", "dump_spec",
    "evaluate", "fit_controller_tire", "init_theta", "knot_movement", "load_spec",
    "make_loss", "make_optimizer", "make_step", "parse_spec", "run", "scenario_objective",
    "sharpness_at", "take", "vehicle_tire_data", "yaw_target",
]
