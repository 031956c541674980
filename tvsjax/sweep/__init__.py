"""Sensitivity sweeps: designs over named parameters, chunked batched execution, autodiff
sensitivities, plots, and scale-out over the devices of one host (JAX sharding) or a Ray
cluster.

A sweep is a TOML file: a `[sweep]` section, one `[[parameter]]` table per swept parameter, and
the base job in the format of `tvsjax.config` (`[simulation]`, optional `[car]`, `[controller]`,
`[driver]`, and exactly ONE run's `[[scenario]]`):

```toml
[sweep]
design = "sobol"        # "grid" (full factorial) | "random" | "lhs" | "sobol"
n = 256                 # number of points (not for grid; a power of 2 for sobol)
seed = 0                # design seed (random, lhs, scrambled sobol)
chunk = 64              # scenarios per compiled batched call (bounds memory)
kpis = ["yaw_rms", "ay_steady", "beta_peak"]   # KPIs kept in the table (default: all)
format = "auto"         # results table: "auto" (Parquet if pyarrow imports, else CSV) |
                        # "parquet" | "csv"

[[parameter]]
name = "plant.h_cg"     # a tvsjax.params name under plant. / controller. / driver. / manoeuvre.
min = 0.25
max = 0.35
unit = "m"              # checked against KNOWN_UNITS for the names listed there
scale = "linear"        # or "log" (min > 0): log-uniform
points = 5              # grid only: levels of this parameter

[simulation]
duration = 5.0

[[scenario]]
kind = "step_steer"
speed = 15.0
```

Parameters are the raw leaves of the `tvsjax.simulate.Scenario` pytree, named as in
`tvsjax.params` ("plant.mass", "plant.mu_road", "controller.p_gain", "controller.yaw_rmax[3]",
"plant.tire.lambda_muy", "manoeuvre.v0"). `plant.*` is the car, `controller.*` what the
controller believes (they are separate: sweeping `plant.mass` does not tell the controller),
`manoeuvre.*` the manoeuvre's data (`manoeuvre.v0` is the initial speed only; the target-speed
profile stays). A scalar sets every element of a per-wheel leaf (`plant.mu_road`); other vector
leaves need an index. Both ends of every range are applied to the base scenario eagerly, with
the range rules of `tvsjax.config` for the car, controller and driver, so a bad range fails
before anything is compiled.

Units: `KNOWN_UNITS` lists the unit of common parameters; a `unit` given for one of them must
match it exactly (the values are never converted). For any other parameter the unit is free
text, informational only (it labels the plots and the table's metadata).

Designs (`design_unit`): points in the unit cube [0, 1)^d, mapped to [min, max] linearly or
log-uniformly. `grid`: the full factorial of `points` levels per parameter (ends included),
first parameter slowest; `random`: i.i.d. uniform (`numpy.random.default_rng(seed)`); `lhs`:
`scipy.stats.qmc.LatinHypercube`; `sobol`: scrambled `scipy.stats.qmc.Sobol` (n a power of 2,
which keeps its balance: every 1-D projection has exactly one point in each of n equal bins).

Execution (`run_sweep`): the design is split into chunks of `chunk` points; each chunk is ONE
call of a jit-compiled, vmapped function of (base scenario, design values (chunk, d)) that
applies `tvsjax.params.set` inside, so every chunk (the last one padded by repeating its last
point) shares one compilation. Every finished chunk is written atomically as its own part file
`parts/part-NNNNN.{parquet,csv}`, and `manifest.json` (with the spec's hash) is rewritten
after it. A sweep that is killed and started again on the same directory with `resume=True`
skips the chunks whose part files exist and ends with the identical table; a different spec in
the same directory is refused. The run directory:

- `spec.toml` (the sweep as given), `manifest.json` (spec hash, chunking, finished parts),
- `parts/part-NNNNN.*` (one per chunk), `results.parquet` or `results.csv` (the tidy table:
  one row per design point: `index`, the parameter values, every kept KPI, `status` (int
  `tvsjax.simulate.Status` flags) and `status_flags` (their names joined by "|", "OK" if none),
- `summary.json` (counts, timings, backend, units), `figures/*.png`.

Backends: `LocalBackend` runs the chunks in this process; with more than one JAX device (GPUs,
or CPU devices forced by `XLA_FLAGS=--xla_force_host_platform_device_count=N` set by the
caller) it runs one chunk per device in each call, each chunk placed whole on its device
(`jax.sharding.SingleDeviceSharding`) and run by the same single-device program, compiled once
per device, the compiles at the same time (`runner.compile_all`); the table is bit-identical
to the one-device table (see `ChunkRunner`: why not one partitioned program). `RayBackend`
(optional extra `tvsjax[ray]`) starts long-lived actors with explicit `num_cpus` /
`num_gpus`; each builds and compiles the chunk function once (with a persistent JAX
compilation cache in its own process) and chunks are actor tasks with retries
(`max_restarts`, `max_task_retries`); the driver writes the parts, so results land in the
driver's run directory.

Autodiff (`sensitivities`): the Jacobian of the KPIs with respect to the parameters at one
point, in one `jax.jacfwd` call (forward mode: one JVP per parameter, no stored residuals) when
there are no more parameters than KPIs, else `jax.jacrev` (one VJP per KPI); normalised as
elasticities e = (∂K/∂p)·p/K (NaN where |K| <= `kpi_tol`, where a relative change means
nothing), ranked by |e| per KPI, written as JSON/CSV with a tornado chart.

Layout (one concern per module, each importing only those above it in this list):
`spec` (the TOML spec, validated before anything compiles) -> `designs` (points) -> `runner`
(the compiled chunk function) -> `table` (result tables) -> `backends` (the `Backend`
protocol, `LocalBackend`, `RayBackend`) -> `sensitivity` / `plots` (autodiff Jacobians,
figures) -> `run` (the run directory: parts, manifest, resume, summary).
"""

from tvsjax.sweep.backends import (
    Backend,
    ChunkJob,
    LocalBackend,
    RayBackend,
    check_ray_address,
    default_cache_dir,
)
from tvsjax.sweep.designs import design_unit, design_values
from tvsjax.sweep.plots import (
    plot_heatmap,
    plot_kpi_vs_parameters,
    plot_tornado,
    write_sweep_figures,
)
from tvsjax.sweep.run import SweepResult, run_sweep
from tvsjax.sweep.runner import ChunkRunner, apply_values
from tvsjax.sweep.sensitivity import (
    Sensitivities,
    jacobian_mode,
    sensitivities,
    spec_sensitivities,
    write_sensitivities,
)
from tvsjax.sweep.spec import (
    DEFAULT_CHUNK,
    DESIGNS,
    EXAMPLE_SPEC,
    FORMAT_VERSION,
    FORMATS,
    GROUPS,
    KNOWN_UNITS,
    MAX_CHUNK,
    MAX_CHUNKS,
    MAX_POINTS,
    PARAMETER_KEYS,
    SCALES,
    SECTIONS,
    SWEEP_KEYS,
    Parameter,
    SweepSpec,
    load_spec,
    parse_spec,
)
from tvsjax.sweep.table import (
    chunk_table,
    columns,
    concat_tables,
    read_table,
    status_flags,
    table_format,
    write_table,
)

__all__ = [
    "Backend", "ChunkJob", "ChunkRunner", "DEFAULT_CHUNK", "DESIGNS", "EXAMPLE_SPEC",
    "FORMAT_VERSION", "FORMATS", "GROUPS", "KNOWN_UNITS", "LocalBackend", "MAX_CHUNK",
    "MAX_CHUNKS", "MAX_POINTS", "PARAMETER_KEYS", "Parameter", "RayBackend", "SCALES",
    "SECTIONS", "SWEEP_KEYS", "Sensitivities", "SweepResult", "SweepSpec", "apply_values",
    "check_ray_address", "chunk_table", "columns", "concat_tables", "default_cache_dir",
    "design_unit", "design_values", "jacobian_mode", "load_spec", "parse_spec",
    "plot_heatmap", "plot_kpi_vs_parameters", "plot_tornado", "read_table", "run_sweep",
    "sensitivities", "spec_sensitivities", "status_flags", "table_format", "write_sensitivities",
    "write_sweep_figures", "write_table",
]
