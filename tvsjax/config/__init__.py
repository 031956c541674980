"""TOML configuration of a simulation job: what `tvsjax simulate` runs.

A job is the PER22 car, controller and driver with named overrides, and a list of scenarios
(manoeuvres). Everything is validated EAGERLY, before anything is traced or run; every error is
a `tvsjax.UserError` whose message starts with the offending key (`simulation.delay`,
`car.mass`, `scenario[2].speed`, ...), says what was wrong and lists what is allowed.

Schema (units SI unless a key ends in `_deg`):

```toml
[simulation]
duration = 20.0             # [s] simulated time (optional; default: the longest manoeuvre)
allocation = "differentiable"   # "differentiable" | "exact" (qpsolvers) | "equal" (no TV)
delay = 0.0                 # [s] sensor-to-motor delay, in [0, 0.5]
decimate = 1                # keep every k-th 15 ms controller step in the time series
noise = [0.0, 0.0, 0.0, 0.0]    # sensor noise std: speed [m/s], yaw rate [rad/s],
                                # wheel speed [rad/s], acceleration [m/s^2]
x64 = false                 # run in float64
device_chunk = 128          # scenarios vectorised together on a device (SimConfig.chunk; 0 =
                            # the whole slice; default 128 on CPU devices, the slice on GPUs)
save_substeps = true        # gradients store each plant substep (faster, more memory;
                            # default: on where batches run in chunks, as on CPU devices)

[car]                       # tvsjax.dynamics.PlantParams by parameter name (tvsjax.params)
mass = 296.0
"tire.lambda_mux" = 1.0     # or, unquoted, a nested table: tire.lambda_mux = 1.0
mu_road = 0.6               # one value for all wheels or 4 (FL, FR, RL, RR)

[controller]                # tvsjax.controller.ControllerParams (p_gain, yaw_rmax, ...)
allocation_mode = "lp"      # "lp" (PER's LP, default) | "slipmin" (slip-minimisation)
power_speed = "measured"    # power-row wheel speeds: "measured" (PER) | "free_rolling"
[driver]                    # tvsjax.driver.DriverParams (kp, ki, ...)

[[scenario]]                # one table per manoeuvre (or family of manoeuvres)
kind = "constant_velocity_turn"     # a key of tvsjax.manoeuvres.BUILDERS
name = "cvt"                # optional, unique; default "<kind>_<table index>"
speed = [6.0, 9.0, 12.0]    # builder arguments; a LIST makes one run per value
steer_deg = 60.0
seed = 0                    # optional noise seed (default: the run's index in the batch)
car.mass = 310.0            # optional per-scenario overrides (car. / controller. / driver.)

[ranges]                    # optional: widen a parameter's PLAUSIBLE range (not its allowed one)
"car.mass" = [50.0, 5000.0] # e.g. to simulate a much heavier vehicle on purpose
```

List-valued builder arguments expand into the cartesian product of all of them; each run is
named `<name>_<key><value>...` (e.g. `cvt_speed6`, `cvt_speed9`, ...). Override values are
values, never products (a list there is a per-wheel or per-knot vector). The static settings
`car.n_substeps`, `car.integrator`, `controller.period`, `controller.power_row`,
`controller.power_speed`, `controller.yaw_form` and `controller.allocation_mode` fix the
compiled program, so they are
allowed in the global `[car]` / `[controller]` sections only (one setting per job).

The range checks: the unit, allowed range and plausible range declared on each parameter's field
(`tvsjax.schema`; the plausible range catches unit mistakes such as grams for kilograms and can be
widened in `[ranges]`), and, for leaves not declared that way yet, the rules in `CONTROLLER_RULES`,
`SHARED_RULES` (gains >= 0, physical sizes > 0, efficiencies in (0, 1],
spline knots increasing) for the rest, and for the manoeuvres `BUILDER_ARG_RULES` plus the
builder's own checks.

API: `parse_config(doc)` (a dict as read from TOML), `load_config(path)`, `default_config()`,
`dump_config(cfg)` (the RESOLVED config: products expanded, builder defaults filled in, the
duration resolved; loading it gives back an equal `Config`), and `build_job(cfg)` ->
`Job(sim_config, names, scenarios)` with the scenarios stacked along a leading batch axis for
`tvsjax.simulate.simulate_batch`.

Layout: `values` (the value checks every job format shares: numbers, integers, tables, unknown
keys, `Rule` ranges), `rules` (ranges and job limits), `job` (parsing into `Config`,
`build_job`), `document` (reading TOML, the default job, writing the resolved form).
"""

from tvsjax.config.document import (
    DEFAULT_TOML,
    default_config,
    default_document,
    dump_config,
    load_config,
    load_document,
    to_document,
)
from tvsjax.config.job import (
    ALLOCATIONS,
    SCENARIO_KEYS,
    SECTIONS,
    SIMULATION_KEYS,
    STATIC_KEYS,
    Config,
    Job,
    Run,
    Simulation,
    apply_overrides,
    build_job,
    parse_config,
)
from tvsjax.config.rules import (
    BUILDER_ARG_RULES,
    CONTROLLER_RULES,
    MAX_DELAY,
    MAX_DURATION,
    MAX_RUNS,
    MIN_DURATION,
    SHARED_RULES,
    STEER_MAX_DEG,
)
from tvsjax.config.values import Rule, flatten, integer, number, reject_unknown, table, type_name

__all__ = [
    "ALLOCATIONS", "BUILDER_ARG_RULES", "CONTROLLER_RULES", "Config", "DEFAULT_TOML",
    "Job", "MAX_DELAY", "MAX_DURATION", "MAX_RUNS", "MIN_DURATION", "Rule", "Run",
    "SCENARIO_KEYS", "SECTIONS", "SHARED_RULES", "SIMULATION_KEYS", "STATIC_KEYS",
    "STEER_MAX_DEG", "Simulation",
    "apply_overrides", "build_job", "default_config", "default_document", "dump_config",
    "flatten", "integer", "load_config", "load_document", "number", "parse_config",
    "reject_unknown", "table", "to_document", "type_name",
]
