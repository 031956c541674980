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
caller) it runs one chunk per device in each call, the batch axis sharded over a 1-D
`jax.sharding.Mesh` of the devices (`NamedSharding`); the table equals the one-device table to
rounding (see `ChunkRunner`). `RayBackend` (optional extra
`tvsjax[ray]`) starts long-lived actors with explicit `num_cpus` / `num_gpus`; each builds and
compiles the chunk function once (with a persistent JAX compilation cache in its own process)
and chunks are actor tasks with retries (`max_restarts`, `max_task_retries`); the driver writes
the parts, so results land in the driver's run directory.

Autodiff (`sensitivities`): the Jacobian of the KPIs with respect to the parameters at one
point, in one `jax.jacfwd` call (forward mode: one JVP per parameter, no stored residuals) when
there are no more parameters than KPIs, else `jax.jacrev` (one VJP per KPI); normalised as
elasticities e = (∂K/∂p)·p/K (NaN where |K| <= `kpi_tol`, where a relative change means
nothing), ranked by |e| per KPI, written as JSON/CSV with a tornado chart.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import hashlib
import io
import json
import math
import os
import re
import socket
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax import config as _config
from tvsjax import params as _params
from tvsjax._errors import UserError
from tvsjax._io import atomic_write, save_figure, write_json, write_text
from tvsjax.kpis import KPI_NAMES, KPI_UNITS

DESIGNS = ("grid", "random", "lhs", "sobol")
"""Values of `sweep.design`."""
SCALES = ("linear", "log")
"""Values of `parameter.scale`."""
FORMATS = ("auto", "parquet", "csv")
"""Values of `sweep.format`."""
SWEEP_KEYS = ("design", "n", "seed", "chunk", "kpis", "format")
"""Keys of the `[sweep]` section."""
PARAMETER_KEYS = ("name", "min", "max", "unit", "scale", "points")
"""Keys of a `[[parameter]]` table."""
SECTIONS = ("sweep", "parameter", *_config.SECTIONS)
"""Top-level sections of a sweep file."""
GROUPS = ("plant", "controller", "driver", "manoeuvre")
"""First component of a swept parameter's name (fields of `tvsjax.simulate.Scenario`)."""

DEFAULT_CHUNK = 256
"""Default `sweep.chunk`."""
MAX_CHUNK = 65_536
"""Largest accepted chunk (one compiled call holds this many closed loops in memory)."""
MAX_POINTS = 1_000_000
"""Largest accepted number of design points."""
MAX_CHUNKS = 10_000
"""Largest accepted number of chunks (part files): a larger design needs a larger chunk."""
FORMAT_VERSION = 1
"""Version of the run directory layout (in the manifest and the hash)."""

KNOWN_UNITS = {
    "plant.mass": "kg",
    "plant.h_cg": "m",
    "plant.izz": "kg*m^2",
    "plant.cda": "m^2",
    "plant.cla": "m^2",
    "plant.rho_air": "kg/m^3",
    "plant.mu_road": "-",
    "plant.roll_split_front": "-",
    "plant.r_eff": "m",
    "plant.t_max": "N*m",
    "plant.p_max": "W",
    "plant.tau_motor": "s",
    "plant.geometry.lf": "m",
    "plant.geometry.lr": "m",
    "plant.geometry.sf": "m",
    "plant.geometry.sr": "m",
    "plant.tire.lambda_mux": "-",
    "plant.tire.lambda_muy": "-",
    "controller.p_gain": "1/s",
    "controller.i_gain": "1/s^2",
    "controller.t_gain": "-",
    "controller.ku": "s^2/m",
    "controller.yaw_rmax": "rad/s",
    "controller.mu_factor_x": "-",
    "controller.mu_factor_y": "-",
    "controller.mass": "kg",
    "controller.cog_height": "m",
    "controller.j_z": "kg*m^2",
    "controller.tire.lambda_mux": "-",
    "controller.tire.lambda_muy": "-",
    "driver.kp": "-",
    "driver.ki": "-",
    "manoeuvre.v0": "m/s",
    "manoeuvre.mu_road": "-",
    "manoeuvre.duration": "s",
    "manoeuvre.t_event": "s",
}
"""Units of common parameters (an indexed name "x[i]" has the unit of "x"). A spec's `unit`
for these must match; for other names it is free, informational text. Values are SI as in
the parameter pytrees and are never converted."""

_SECTION_OF = {"plant": "car", "controller": "controller", "driver": "driver"}


# --- the spec ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One swept parameter: `name` (tvsjax.params), range [`lo`, `hi`], `unit`, `scale`, and
    `points` (grid levels; None for other designs)."""

    name: str
    lo: float
    hi: float
    unit: str = ""
    scale: str = "linear"
    points: int | None = None

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map u in [0, 1] to [lo, hi] (linear, or log-uniform for scale = "log")."""
        u = np.asarray(u, dtype=float)
        if self.scale == "log":
            return np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: design settings, parameters and the base job (`tvsjax.config.Config`
    with exactly one run). `n` is the number of design points (for a grid: the product of the
    levels). `document` is the TOML document it was parsed from."""

    design: str
    n: int
    seed: int
    chunk: int
    kpis: tuple[str, ...]
    format: str
    parameters: tuple[Parameter, ...]
    job: _config.Config
    document: Mapping[str, Any] = dataclasses.field(compare=False, repr=False)
    source: str = dataclasses.field(default="sweep", compare=False)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.chunk)

    def normalized(self) -> dict[str, Any]:
        """The resolved spec as plain data (what the hash covers)."""
        return {
            "format_version": FORMAT_VERSION,
            "sweep": {
                "design": self.design,
                "n": self.n,
                "seed": self.seed,
                "chunk": self.chunk,
                "kpis": list(self.kpis),
            },
            "parameter": [dataclasses.asdict(p) for p in self.parameters],
            "job": _config.to_document(self.job),
        }

    @property
    def hash(self) -> str:
        """sha256 of the resolved spec (comments and formatting of the file do not count; the
        table format does not either: it does not change the values)."""
        text = json.dumps(self.normalized(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()


def _number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise UserError(f"{key}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise UserError(f"{key}: must be finite, got {v}")
    return v


def _int(v: Any, key: str, lo: int, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise UserError(f"{key}: expected an integer, got {v!r}")
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise UserError(f"{key} = {v}: must be {rng}")
    return v


def _unknown(keys: Iterable[str], allowed: Sequence[str], where: str) -> None:
    for k in keys:
        if k not in allowed:
            raise UserError(f"{where}{k}: unknown key; allowed: {', '.join(allowed)}")


def parse_spec(doc: Mapping[str, Any], source: str = "sweep") -> SweepSpec:
    """Validate a sweep document (a dict as read from TOML) into a `SweepSpec`.

    Every error is a `UserError` naming the key (`sweep.n`, `parameter[1].min`, ...), raised
    before anything is compiled: the base job is parsed by `tvsjax.config`, both ends of every
    range are applied to the base scenario, and the design's size is checked against
    `MAX_POINTS` and `MAX_CHUNKS`.
    """
    try:
        return _parse_spec(doc, source)
    except UserError as exc:
        raise UserError(f"{source}: {exc}") from None


def _parse_spec(doc: Mapping[str, Any], source: str) -> SweepSpec:
    if not isinstance(doc, Mapping):
        raise UserError("expected a TOML document")
    _unknown(doc, SECTIONS, "")
    sw = doc.get("sweep")
    if not isinstance(sw, Mapping):
        raise UserError(f"[sweep]: missing section (keys: {', '.join(SWEEP_KEYS)})")
    _unknown(sw, SWEEP_KEYS, "sweep.")
    design = sw.get("design", "sobol")
    if design not in DESIGNS:
        raise UserError(f"sweep.design = {design!r}: choose one of {', '.join(DESIGNS)}")
    seed = _int(sw.get("seed", 0), "sweep.seed", 0, 2**32 - 1)
    chunk = _int(sw.get("chunk", DEFAULT_CHUNK), "sweep.chunk", 1, MAX_CHUNK)
    fmt = sw.get("format", "auto")
    if fmt not in FORMATS:
        raise UserError(f"sweep.format = {fmt!r}: choose one of {', '.join(FORMATS)}")
    kpis = sw.get("kpis", list(KPI_NAMES))
    if not isinstance(kpis, list) or not kpis or not all(isinstance(k, str) for k in kpis):
        raise UserError(f"sweep.kpis: expected a non-empty list of KPI names, got {kpis!r}")
    for k in kpis:
        if k not in KPI_NAMES:
            raise UserError(f"sweep.kpis: unknown KPI {k!r}; known: {', '.join(KPI_NAMES)}")
    if len(set(kpis)) != len(kpis):
        raise UserError("sweep.kpis: a KPI is listed twice")

    # the base job (config.py validates it and names keys as simulation.x / scenario[0].x)
    job_doc = {k: v for k, v in doc.items() if k in _config.SECTIONS}
    job = _config.parse_config(job_doc, source="base job")
    if len(job.runs) != 1:
        raise UserError(
            f"[[scenario]]: a sweep needs exactly one base run, the job makes {len(job.runs)} "
            f"({', '.join(job.names[:5])}{', ...' if len(job.runs) > 5 else ''}); drop the "
            "lists and sweep the values as [[parameter]] instead"
        )

    tables = doc.get("parameter")
    if not tables:
        raise UserError("[[parameter]]: no parameters; add at least one [[parameter]] table")
    if not isinstance(tables, list):
        raise UserError("parameter: expected an array of tables; write [[parameter]]")
    base = _base_scenario_eager(job)
    parameters = []
    for i, t in enumerate(tables):
        parameters.append(_parameter(i, t, design, base))
    names = [p.name for p in parameters]
    for i, nm in enumerate(names):
        if nm in names[:i]:
            raise UserError(
                f"parameter[{i}].name = {nm!r}: already swept by parameter [{names.index(nm)}]"
            )

    if design == "grid":
        if "n" in sw:
            raise UserError(
                "sweep.n: not used by a grid (its size is the product of each parameter's "
                "points); remove it"
            )
        n = math.prod(p.points for p in parameters)
        if n > MAX_POINTS:
            raise UserError(
                f"[[parameter]] points: the grid has {n} points, more than {MAX_POINTS}"
            )
    else:
        if "n" not in sw:
            raise UserError(f"sweep.n: required for design {design!r} (number of points)")
        n = _int(sw["n"], "sweep.n", 1, MAX_POINTS)
        if design == "sobol" and n & (n - 1):
            lo = 1 << (n.bit_length() - 1)
            raise UserError(
                f"sweep.n = {n}: a Sobol design needs a power of 2 to keep its balance "
                f"properties; use {lo} or {2 * lo}, or design = 'lhs'"
            )
    n_chunks = -(-n // chunk)
    if n_chunks > MAX_CHUNKS:
        raise UserError(
            f"sweep.chunk = {chunk}: {n} points make {n_chunks} chunks, more than {MAX_CHUNKS}; "
            f"use sweep.chunk >= {-(-n // MAX_CHUNKS)}"
        )
    return SweepSpec(
        design=design,
        n=n,
        seed=seed,
        chunk=chunk,
        kpis=tuple(kpis),
        format=fmt,
        parameters=tuple(parameters),
        job=job,
        document=doc,
        source=source,
    )


def _unit_key(name: str) -> str:
    return re.sub(r"\[\d+\]$", "", name)


def _parameter(i: int, t: Any, design: str, base) -> Parameter:
    where = f"parameter[{i}]"
    if not isinstance(t, Mapping):
        raise UserError(f"{where}: expected a table")
    _unknown(t, PARAMETER_KEYS, f"{where}.")
    name = t.get("name")
    if not isinstance(name, str) or not name:
        raise UserError(f"{where}.name: missing; a tvsjax.params name such as 'plant.h_cg'")
    group = name.split(".", 1)[0]
    if group not in GROUPS:
        hint = " (the car is 'plant.' here)" if group == "car" else ""
        raise UserError(
            f"{where}.name = {name!r}: must start with one of "
            f"{', '.join(g + '.' for g in GROUPS)}{hint}"
        )
    try:
        _params.get(base, name)
    except UserError as exc:
        raise UserError(f"{where}.name: {exc}") from None
    for k in ("min", "max"):
        if k not in t:
            raise UserError(f"{where}.{k}: missing")
    lo = _number(t["min"], f"{where}.min")
    hi = _number(t["max"], f"{where}.max")
    if not lo < hi:
        what = "empty" if lo == hi else "inverted"
        raise UserError(
            f"{where} ({name}): {what} range min = {lo:g}, max = {hi:g}; need min < max"
        )
    scale = t.get("scale", "linear")
    if scale not in SCALES:
        raise UserError(f"{where}.scale = {scale!r}: choose one of {', '.join(SCALES)}")
    if scale == "log" and lo <= 0:
        raise UserError(f"{where}.min = {lo:g}: a log scale needs min > 0")
    known = KNOWN_UNITS.get(_unit_key(name))
    unit = t.get("unit", known or "")
    if not isinstance(unit, str):
        raise UserError(f"{where}.unit: expected a string, got {unit!r}")
    if known is not None and unit != known:
        raise UserError(
            f"{where}.unit = {unit!r}: {name} is in {known!r} (values are never converted)"
        )
    points = None
    if design == "grid":
        if "points" not in t:
            raise UserError(f"{where}.points: required for design 'grid' (levels, >= 2)")
        points = _int(t["points"], f"{where}.points", 2, MAX_POINTS)
    elif "points" in t:
        raise UserError(f"{where}.points: only for design 'grid'; the design has sweep.n points")
    for key, v in ((f"{where}.min", lo), (f"{where}.max", hi)):
        _check_value(base, name, v, key)
    return Parameter(name=name, lo=lo, hi=hi, unit=unit, scale=scale, points=points)


def _check_value(base, name: str, v: float, key: str) -> None:
    """Apply `name = v` to the base scenario with the config's range rules (eagerly)."""
    group, rest = name.split(".", 1)
    try:
        if group in _SECTION_OF:
            tree = getattr(base, group)
            _config._apply_overrides(tree, _SECTION_OF[group], {rest: v}, f"{key}: {group}.")
        else:
            _params.set(base, name, v)
            if name == "manoeuvre.v0" and not 0.0 <= v <= 40.0:
                raise UserError("the initial speed must be in [0, 40] m/s")
            if name == "manoeuvre.duration" and v <= 0:
                raise UserError("the duration must be > 0 s")
    except UserError as exc:
        msg = str(exc)
        raise UserError(msg if msg.startswith(key) else f"{key} = {v:g} ({name}): {msg}") from None


def _base_scenario_eager(job: _config.Config):
    import jax

    built = _config.build_job(job)
    return jax.tree.map(lambda a: a[0], built.scenarios)


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Read and validate a sweep TOML file."""
    return parse_spec(load_document(path), source=os.fspath(path))


load_document = _config.load_document  # one TOML reader for every job file


EXAMPLE_SPEC = """\
# tvsjax sweep: how do yaw tracking and grip use change with CoG height, friction, mass,
# tire scaling and the yaw-rate P gain? Run it with:
#   tvsjax sweep THIS_FILE.toml --out runs/sweep_step_steer [--backend ray]

[sweep]
design = "sobol"            # "grid" | "random" | "lhs" | "sobol" (n a power of 2)
n = 256                     # design points (grid: product of each parameter's points)
seed = 0
chunk = 64                  # scenarios per compiled batched call
kpis = ["yaw_rms", "ay_peak", "ay_steady", "beta_peak", "yaw_gain", "energy"]

[[parameter]]
name = "plant.h_cg"         # CoG height of the car [m]
min = 0.25
max = 0.35
unit = "m"

[[parameter]]
name = "plant.mu_road"      # road friction scale, all four wheels
min = 0.5
max = 1.0

[[parameter]]
name = "plant.mass"
min = 270.0
max = 330.0
unit = "kg"

[[parameter]]
name = "plant.tire.lambda_muy"
min = 0.8
max = 1.1

[[parameter]]
name = "controller.p_gain"
min = 5.0
max = 60.0
unit = "1/s"
scale = "log"

[simulation]                # the base job, as in 'tvsjax config show'
duration = 5.0

[[scenario]]
kind = "step_steer"
name = "step_steer"
speed = 15.0
steer_deg = 45.0
"""
"""An example sweep spec (`tvsjax sweep --example`)."""


# --- designs -------------------------------------------------------------------------------------


def design_unit(spec: SweepSpec) -> np.ndarray:
    """The design in the unit cube, shape (n, d), float64 (deterministic given the spec)."""
    d = len(spec.parameters)
    if spec.design == "grid":
        axes = [np.linspace(0.0, 1.0, p.points) for p in spec.parameters]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.reshape(-1) for m in mesh], axis=1)
    if spec.design == "random":
        return np.random.default_rng(spec.seed).random((spec.n, d))
    from scipy.stats import qmc

    if spec.design == "lhs":
        return qmc.LatinHypercube(d, rng=spec.seed).random(spec.n)
    sob = qmc.Sobol(d, scramble=True, rng=spec.seed)
    return sob.random_base2(int(round(math.log2(spec.n))))


def design_values(spec: SweepSpec) -> np.ndarray:
    """The design in parameter units, shape (n, d), float64; column j is `spec.names[j]`."""
    u = design_unit(spec)
    return np.stack([p.from_unit(u[:, j]) for j, p in enumerate(spec.parameters)], axis=1)


# --- the compiled chunk function -----------------------------------------------------------------


def _x64(flag: bool):
    import jax

    return jax.enable_x64(True) if flag else contextlib.nullcontext()


def apply_values(scenario, names: Sequence[str], values):
    """`scenario` with `names[j]` set to `values[j]` (works on traced values)."""
    for j, name in enumerate(names):
        scenario = _params.set(scenario, name, values[j])
    return scenario


class ChunkRunner:
    """Simulate chunks of design points with ONE compiled program.

    `run(values)` takes (m, d) parameter values (m <= `size`), pads them to `size` rows by
    repeating the last one, and returns (kpis (m, K) float64, status (m,) int64).

    With several `devices`, `run_group` runs one chunk PER DEVICE at the same time: each
    device holds its chunk (`jax.sharding.SingleDeviceSharding`), so `size` bounds the memory
    of every device, and each runs the same single-device program, compiled once per device
    and dispatched asynchronously. **Why not one `NamedSharding`-partitioned program:** XLA
    emits slightly different floating-point code for a partitioned program, and the closed
    loop amplifies last-bit differences ~1e3-1e4 times (measured: up to 1e-3 relative in
    float32 on peak KPIs); with the per-device program the multi-device table is bit-identical
    to the single-device one (tested), as Ray's is.
    `run_group(blocks)` runs up to n_devices chunks in one call.
    """

    def __init__(
        self,
        base,
        sim_config,
        names: Sequence[str],
        kpis: Sequence[str],
        size: int,
        *,
        devices: Sequence[Any] | None = None,
        x64: bool = False,
    ):
        import jax

        self.base = base
        self.sim_config = sim_config
        self.names = tuple(names)
        self.kpis = tuple(kpis)
        self.x64 = x64
        self.devices = list(devices) if devices is not None and len(devices) > 1 else None
        self.n_devices = len(self.devices) if self.devices else 1
        self.size = size
        self.compile_s: float | None = None
        self._compiled = None
        self._placements = None
        if self.devices:
            from jax.sharding import SingleDeviceSharding

            self._placements = [SingleDeviceSharding(d) for d in self.devices]
        names_, kpis_ = self.names, self.kpis

        def one(base, row):
            import jax.numpy as jnp

            from tvsjax.simulate import simulate

            res = simulate(apply_values(base, names_, row), sim_config)
            return jnp.stack([res.kpis[k] for k in kpis_]), res.status

        self._fn = jax.jit(jax.vmap(one, in_axes=(None, 0)))

    @classmethod
    def from_spec(cls, spec: SweepSpec, *, devices=None) -> ChunkRunner:
        x64 = spec.job.simulation.x64
        with _x64(x64):
            job = _config.build_job(spec.job)
            import jax

            base = jax.tree.map(lambda a: a[0], job.scenarios)
        return cls(
            base, job.sim_config, spec.names, spec.kpis, spec.chunk, devices=devices, x64=x64
        )

    def _args(self, values: np.ndarray, device: int = 0):
        import jax
        import jax.numpy as jnp

        with _x64(self.x64):
            vals = jnp.asarray(values, dtype=jnp.result_type(float))
            base = self.base
            if self._placements is not None:
                base = jax.device_put(base, self._placements[device])
                vals = jax.device_put(vals, self._placements[device])
        return base, vals

    def compile(self) -> float:
        """Compile (ahead of time, once per device) and return the compile time [s];
        idempotent."""
        if self._compiled is None:
            t0 = time.perf_counter()
            with _x64(self.x64):
                zeros = np.zeros((self.size, len(self.names)))
                self._compiled = [
                    self._fn.lower(*self._args(zeros, i)).compile() for i in range(self.n_devices)
                ]
            self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def run(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """KPIs (m, K) and status (m,) of one chunk of m <= `size` points."""
        return self.run_group([values])[0]

    def run_group(self, blocks: Sequence[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Up to `n_devices` chunks at once, one per device."""
        import jax

        if not 1 <= len(blocks) <= self.n_devices:
            raise ValueError(f"1..{self.n_devices} chunks per call, got {len(blocks)}")
        padded = []
        for values in blocks:
            values = np.asarray(values, dtype=float)
            m = values.shape[0]
            if not 1 <= m <= self.size or values.shape[1:] != (len(self.names),):
                raise ValueError(
                    f"values must be (1..{self.size}, {len(self.names)}): {values.shape}"
                )
            padded.append(values[np.minimum(np.arange(self.size), m - 1)])
        self.compile()
        with _x64(self.x64):
            # dispatch every chunk to its device first (asynchronous), then collect
            pending = [self._compiled[i](*self._args(v, i)) for i, v in enumerate(padded)]
            fetched = jax.device_get(pending)
        out = []
        for (kp, st), values in zip(fetched, blocks, strict=True):
            m = len(values)
            out.append((np.asarray(kp, dtype=np.float64)[:m], np.asarray(st, dtype=np.int64)[:m]))
        return out


# --- tables --------------------------------------------------------------------------------------


def status_flags(code: int) -> str:
    """Names of the `Status` flags in `code`, joined by "|" ("OK" if none)."""
    from tvsjax.simulate import Status

    names = [f.name for f in Status if f.value and (int(code) & f.value)]
    return "|".join(names) or "OK"


def columns(spec: SweepSpec) -> list[str]:
    """Column names of the results table, in order."""
    return ["index", *spec.names, *spec.kpis, "status", "status_flags"]


def chunk_table(
    spec: SweepSpec, cid: int, values: np.ndarray, kpis: np.ndarray, status: np.ndarray
) -> dict[str, np.ndarray]:
    """The table rows of chunk `cid` (a dict of equal-length columns, in `columns` order)."""
    start = cid * spec.chunk
    m = values.shape[0]
    t: dict[str, np.ndarray] = {"index": np.arange(start, start + m, dtype=np.int64)}
    for j, name in enumerate(spec.names):
        t[name] = np.asarray(values[:, j], dtype=np.float64)
    for k, name in enumerate(spec.kpis):
        t[name] = np.asarray(kpis[:, k], dtype=np.float64)
    t["status"] = np.asarray(status, dtype=np.int64)
    t["status_flags"] = np.asarray([status_flags(s) for s in status], dtype=object)
    return t


def table_format(requested: str) -> str:
    """ "parquet" or "csv" for a `sweep.format` ("auto": parquet if pyarrow imports)."""
    if requested == "csv":
        return "csv"
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        if requested == "parquet":
            raise UserError(
                "sweep.format = 'parquet' needs pyarrow: pip install 'tvsjax[parquet]' (or "
                "use format = 'csv' / 'auto')"
            ) from None
        return "csv"
    return "parquet"


def write_table(path: str | os.PathLike, table: Mapping[str, np.ndarray], fmt: str) -> None:
    """Write a table atomically as Parquet or CSV (floats as shortest round-trip text)."""
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {}
        for k, v in table.items():
            arrays[k] = pa.array(list(v), type=pa.string()) if v.dtype == object else pa.array(v)
        buf = io.BytesIO()
        pq.write_table(pa.table(arrays), buf)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
        return
    with atomic_write(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        keys = list(table)
        w.writerow(keys)
        cols = [table[k] for k in keys]
        for i in range(len(cols[0]) if cols else 0):
            w.writerow([_cell(c[i]) for c in cols])


def _cell(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v)


def read_table(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a results (or part) table written by `write_table` (by its suffix)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        tab = pq.read_table(path)
        out = {}
        for name in tab.column_names:
            col = tab.column(name).to_pylist()
            out[name] = np.asarray(col, dtype=object if name == "status_flags" else None)
        return out
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(header):
        raw = [r[j] for r in body]
        if name == "status_flags":
            out[name] = np.asarray(raw, dtype=object)
        elif name in ("index", "status"):
            out[name] = np.asarray([int(x) for x in raw], dtype=np.int64)
        else:
            out[name] = np.asarray([float(x) for x in raw], dtype=np.float64)
    return out


def concat_tables(tables: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = list(tables[0])
    return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in keys}


# --- backends ------------------------------------------------------------------------------------

ChunkJob = tuple[int, np.ndarray]  # (chunk id, values (m, d))


class LocalBackend:
    """Run the chunks in this process, sharded over `devices` (default: every device of JAX's
    default backend; one device = no sharding). `runner`: reuse an existing `ChunkRunner`."""

    name = "local"

    def __init__(self, devices: Sequence[Any] | None = None, runner: ChunkRunner | None = None):
        self.devices = devices
        self.runner = runner
        self.compile_s: float | None = None

    def connect(self) -> None:
        """Nothing to connect to: the local backend runs in this process."""

    def describe(self) -> dict[str, Any]:
        import jax

        devs = self.devices if self.devices is not None else jax.devices()
        return {
            "backend": "local",
            "devices": [str(d) for d in devs],
            "jax_backend": jax.default_backend(),
        }

    def start(self, spec: SweepSpec) -> None:
        import jax

        if self.runner is None:
            devs = self.devices if self.devices is not None else jax.devices()
            self.runner = ChunkRunner.from_spec(spec, devices=devs if len(devs) > 1 else None)
        self.compile_s = self.runner.compile()

    def map(self, jobs: Sequence[ChunkJob]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        jobs = list(jobs)
        step = self.runner.n_devices
        for g in range(0, len(jobs), step):
            group = jobs[g : g + step]
            results = self.runner.run_group([v for _, v in group])
            for (cid, _), (kp, st) in zip(group, results, strict=True):
                yield cid, kp, st

    def close(self) -> None:
        """Nothing to release (the compiled runner is kept for reuse)."""


def default_cache_dir() -> str:
    """Persistent JAX compilation cache of the Ray actors: $TVSJAX_JAX_CACHE, else
    ~/.cache/tvsjax/jax (on each node)."""
    return os.environ.get("TVSJAX_JAX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "tvsjax", "jax"
    )


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """Fail fast (UserError) if a "host:port" or "ray://host:port" address does not accept a
    TCP connection; "auto" and "local" are left to `ray.init`."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise UserError(
            f"--ray-address {address!r}: expected HOST:PORT (the head's GCS address, e.g. "
            "10.0.0.1:6379), ray://HOST:10001 (Ray client) or 'auto'"
        )
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise UserError(
            f"--ray-address {address}: cannot reach the Ray head ({exc}); start it with "
            "'ray start --head' there, check the address and port, or use --backend local"
        ) from None


class RayBackend:
    """Run the chunks on Ray actors (optional extra: pip install 'tvsjax[ray]').

    `address`: an existing cluster ("HOST:PORT", "ray://HOST:10001", "auto"); None starts a
    local Ray instance with `workers * num_cpus` CPUs unless Ray is already initialised in
    this process. Each of the `workers` actors reserves `num_cpus` CPUs and `num_gpus` GPUs,
    builds the base scenario from the spec document, enables a persistent JAX compilation
    cache at `cache_dir` (in the actor's own process) and compiles the chunk function once;
    chunks are actor tasks that Ray retries (`max_task_retries`) on a restarted actor
    (`max_restarts`) when a worker dies.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        workers: int = 2,
        num_cpus: float = 1,
        num_gpus: float = 0,
        cache_dir: str | None = None,
        max_retries: int = 3,
        runtime_env: Mapping[str, Any] | None = None,
    ):
        if workers < 1:
            raise UserError(f"--workers must be >= 1, got {workers}")
        if num_cpus <= 0 or num_gpus < 0:
            raise UserError("--cpus-per-worker must be > 0 and --gpus-per-worker >= 0")
        self.address = address
        self.workers = workers
        self.num_cpus = num_cpus
        self.num_gpus = num_gpus
        self.cache_dir = cache_dir
        self.max_retries = max_retries
        self.runtime_env = dict(runtime_env) if runtime_env else None
        self.compile_s: float | None = None
        self._actors: list[Any] = []
        self._started_ray = False
        self._ray = None
        self._resources: dict[str, float] = {}

    def connect(self) -> None:
        """Import Ray and connect (or start a local instance); UserError when that fails."""
        try:
            import ray
        except ImportError:
            raise UserError(
                "--backend ray needs Ray: pip install 'tvsjax[ray]' (or use --backend local)"
            ) from None
        self._ray = ray
        if self.address is not None:
            check_ray_address(self.address)
        if not ray.is_initialized():
            self._init()
        res = ray.cluster_resources()
        self._resources = {k: v for k, v in res.items() if k in ("CPU", "GPU")}
        need = {"CPU": self.workers * self.num_cpus, "GPU": self.workers * self.num_gpus}
        for k, v in need.items():
            if v > self._resources.get(k, 0.0):  # an autoscaler may still add nodes: no error
                print(
                    f"tvsjax sweep: warning: {self.workers} Ray workers need {v:g} {k} in all, "
                    f"the cluster has {self._resources.get(k, 0.0):g} now; actors wait until "
                    "the resources appear",
                    file=sys.stderr,
                )

    def _init(self) -> None:
        ray = self._ray
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if self.runtime_env:
            kw["runtime_env"] = self.runtime_env
        try:
            with warnings.catch_warnings():
                # ray.init starts its daemons with fork+exec; JAX warns about any fork, but
                # nothing of JAX runs in the child before the exec.
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                if self.address is None:
                    ray.init(num_cpus=math.ceil(self.workers * self.num_cpus), **kw)
                else:
                    ray.init(address=self.address, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise UserError(f"--ray-address {self.address}: cannot connect to Ray: {exc}") from None
        self._started_ray = True

    def describe(self) -> dict[str, Any]:
        res = self._resources
        return {
            "backend": "ray",
            "address": self.address,
            "workers": self.workers,
            "num_cpus_per_worker": self.num_cpus,
            "num_gpus_per_worker": self.num_gpus,
            "cluster_resources": {k: v for k, v in res.items() if k in ("CPU", "GPU")},
            "cache_dir": self.cache_dir or default_cache_dir(),
        }

    def start(self, spec: SweepSpec) -> None:
        ray = self._ray
        actor_cls = ray.remote(_SweepWorker).options(
            num_cpus=self.num_cpus,
            num_gpus=self.num_gpus,
            max_restarts=self.max_retries,
            max_task_retries=self.max_retries,
        )
        doc = _plain(spec.document)
        self._actors = [
            actor_cls.remote(doc, spec.source, self.cache_dir) for _ in range(self.workers)
        ]
        times = ray.get([a.compile.remote() for a in self._actors])
        self.compile_s = max(times)

    def map(self, jobs: Sequence[ChunkJob]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        from ray.util import ActorPool

        pool = ActorPool(self._actors)
        yield from pool.map_unordered(lambda a, job: a.run_chunk.remote(*job), list(jobs))

    def close(self) -> None:
        ray = self._ray
        for a in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(a)
        self._actors = []
        if self._started_ray:
            ray.shutdown()
            self._started_ray = False


class _SweepWorker:
    """A Ray actor body (wrapped by `ray.remote` in `RayBackend.start`)."""

    def __init__(self, doc: Mapping[str, Any], source: str, cache_dir: str | None):
        import jax

        # The actor owns its process: enabling the persistent cache here changes no user state.
        cache = cache_dir or default_cache_dir()
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        spec = parse_spec(doc, source)
        self.runner = ChunkRunner.from_spec(spec)

    def compile(self) -> float:
        return self.runner.compile()

    def run_chunk(self, cid: int, values: np.ndarray):
        kp, st = self.runner.run(values)
        return cid, kp, st


def _plain(doc: Any) -> Any:
    """A TOML document as plain dicts/lists (tomllib's types pickle, but be explicit)."""
    if isinstance(doc, Mapping):
        return {k: _plain(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_plain(v) for v in doc]
    return doc


# --- running a sweep -----------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """What `run_sweep` returns: the run directory, the table (columns), the summary dict."""

    out: Path
    table: dict[str, np.ndarray]
    summary: dict[str, Any]

    @property
    def table_path(self) -> Path:
        return self.out / self.summary["table"]


def _part_path(out: Path, cid: int, fmt: str) -> Path:
    return out / "parts" / f"part-{cid:05d}.{fmt}"


def _prepare_dir(out: Path, spec: SweepSpec, resume: bool, fmt: str) -> tuple[str, set[int]]:
    """Check `out` against `spec`; returns (table format, finished chunk ids)."""
    man_path = out / "manifest.json"
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if man_path.exists():
        try:
            manifest = json.loads(man_path.read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{man_path}: unreadable manifest ({exc})") from None
        if manifest.get("spec_hash") != spec.hash:
            raise UserError(
                f"--out {out}: holds a different sweep (spec hash "
                f"{str(manifest.get('spec_hash'))[:12]}, this spec {spec.hash[:12]}); use "
                "another --out directory"
            )
        if not resume:
            raise UserError(
                f"--out {out}: already holds this sweep; pass --resume to continue it (finished "
                "chunks are skipped) or choose another --out"
            )
        fmt = manifest["table_format"]
        if fmt == "parquet":
            table_format("parquet")  # pyarrow must still be importable
        done = set()
        for cid in range(spec.n_chunks):
            if _part_path(out, cid, fmt).exists():
                done.add(cid)
        return fmt, done
    if out.exists() and any(out.iterdir()):
        raise UserError(f"--out {out}: directory exists, is not empty and is not a sweep")
    return fmt, set()


def _write_manifest(out: Path, spec: SweepSpec, fmt: str, done: set[int], created: str) -> None:
    from tvsjax._version import __version__

    write_json(
        out / "manifest.json",
        {
            "format_version": FORMAT_VERSION,
            "spec_hash": spec.hash,
            "created": created,
            "tvsjax_version": __version__,
            "n_points": spec.n,
            "chunk": spec.chunk,
            "n_chunks": spec.n_chunks,
            "table_format": fmt,
            "columns": columns(spec),
            "finished_chunks": sorted(done),
            "parts": {str(c): str(_part_path(out, c, fmt).relative_to(out)) for c in sorted(done)},
        },
    )


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    *,
    backend: Any = None,
    resume: bool = False,
    progress: bool = True,
    figures: bool = True,
    after_chunk: Callable[[int], None] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep into the run directory `out` (see the module docstring).

    `backend`: a `LocalBackend` (default) or `RayBackend`. Everything that can fail on user
    input (the directory, the spec hash, the Ray address, pyarrow for Parquet) fails before
    any simulation. `after_chunk(cid)` is called after each part file is written (tests use
    it to simulate a kill).
    """
    from tqdm.auto import tqdm

    out = Path(out)
    backend = backend if backend is not None else LocalBackend()
    fmt, done = _prepare_dir(out, spec, resume, table_format(spec.format))
    values = design_values(spec)
    backend.connect()
    created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "spec.toml").exists():
        import tomli_w

        write_text(
            out / "spec.toml",
            f"# sweep spec from {spec.source}, hash {spec.hash}\n"
            + tomli_w.dumps(_plain(spec.document)),
        )
    _write_manifest(out, spec, fmt, done, created)
    jobs = [
        (cid, values[cid * spec.chunk : (cid + 1) * spec.chunk])
        for cid in range(spec.n_chunks)
        if cid not in done
    ]
    t0 = time.perf_counter()
    n_new = 0
    if jobs:
        try:
            backend.start(spec)
            t_run = time.perf_counter()
            with tqdm(
                total=spec.n,
                initial=spec.n - sum(len(v) for _, v in jobs),
                unit="pt",
                desc=f"sweep ({backend.name})",
                disable=not progress,
            ) as bar:
                for cid, kp, st in backend.map(jobs):
                    tab = chunk_table(spec, cid, values[cid * spec.chunk :][: len(st)], kp, st)
                    write_table(_part_path(out, cid, fmt), tab, fmt)
                    done.add(cid)
                    _write_manifest(out, spec, fmt, done, created)
                    n_new += len(st)
                    bar.update(len(st))
                    if after_chunk is not None:
                        after_chunk(cid)
            run_s = time.perf_counter() - t_run
        finally:
            backend.close()
    else:
        run_s = 0.0
    total_s = time.perf_counter() - t0
    table = concat_tables([read_table(_part_path(out, c, fmt)) for c in range(spec.n_chunks)])
    table_name = f"results.{fmt}"
    write_table(out / table_name, table, fmt)
    fig_files = write_sweep_figures(spec, table, out / "figures") if figures else []
    counts: dict[str, int] = {}
    for flags in table["status_flags"]:
        for f in str(flags).split("|"):
            counts[f] = counts.get(f, 0) + 1
    summary = _summary(
        spec,
        backend,
        table_name,
        counts,
        fig_files,
        {
            "compile_s": backend.compile_s,
            "run_s": run_s,
            "total_s": total_s,
            "points_this_session": n_new,
            "points_per_s": n_new / run_s if run_s > 0 else None,
            "note": "run_s excludes compilation (compile_s: slowest worker)",
        },
    )
    write_json(out / "summary.json", summary)
    return SweepResult(out=out, table=table, summary=summary)


def _summary(spec, backend, table_name, counts, fig_files, timing) -> dict[str, Any]:
    import jax

    from tvsjax._version import __version__

    return {
        "tvsjax_version": __version__,
        "jax_version": jax.__version__,
        "source": spec.source,
        "spec": "spec.toml",
        "spec_hash": spec.hash,
        "design": spec.design,
        "n_points": spec.n,
        "chunk": spec.chunk,
        "n_chunks": spec.n_chunks,
        "duration_s": spec.job.simulation.duration,
        "run": spec.job.runs[0].name,
        "parameters": [dataclasses.asdict(p) for p in spec.parameters],
        "kpis": {k: KPI_UNITS[k] for k in spec.kpis},
        "table": table_name,
        "status_counts": counts,
        "backend": backend.describe(),
        "timing": timing,
        "figures": fig_files,
    }


# --- plots ---------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _fname(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def plot_kpi_vs_parameters(
    spec: SweepSpec, table: Mapping[str, np.ndarray], kpi: str, path: str | os.PathLike
) -> None:
    """Scatter of `kpi` against each parameter (one panel each; flagged runs in red)."""
    plt = _plt()
    d = len(spec.parameters)
    cols = min(d, 3)
    rows = -(-d // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    ok = np.asarray(table["status"]) == 0
    y = np.asarray(table[kpi], dtype=float)
    for j, p in enumerate(spec.parameters):
        ax = axes[j // cols][j % cols]
        x = np.asarray(table[p.name], dtype=float)
        ax.scatter(x[ok], y[ok], s=8, alpha=0.6, label="OK")
        if np.any(~ok):
            ax.scatter(
                x[~ok], y[~ok], s=10, alpha=0.8, color="tab:red", marker="x", label="flagged"
            )
        if p.scale == "log":
            ax.set_xscale("log")
        ax.set_xlabel(_label(p.name, p.unit))
        ax.set_ylabel(_label(kpi, KPI_UNITS[kpi]))
        ax.grid(True, alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7)
    for j in range(d, rows * cols):
        axes[j // cols][j % cols].set_visible(False)
    fig.suptitle(f"{kpi}: {spec.design} design, {spec.n} points")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def plot_heatmap(
    spec: SweepSpec, table: Mapping[str, np.ndarray], kpi: str, path: str | os.PathLike
) -> None:
    """Heat map of `kpi` over a two-parameter grid (first parameter on the y axis)."""
    plt = _plt()
    p, q = spec.parameters
    z = np.asarray(table[kpi], dtype=float).reshape(p.points, q.points)
    xp = np.asarray(table[p.name]).reshape(p.points, q.points)[:, 0]
    xq = np.asarray(table[q.name]).reshape(p.points, q.points)[0, :]
    fig, ax = plt.subplots(figsize=(6, 4.6))
    mesh = ax.pcolormesh(xq, xp, z, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=_label(kpi, KPI_UNITS[kpi]))
    if q.scale == "log":
        ax.set_xscale("log")
    if p.scale == "log":
        ax.set_yscale("log")
    ax.set_xlabel(_label(q.name, q.unit))
    ax.set_ylabel(_label(p.name, p.unit))
    ax.set_title(f"{kpi} over the {p.points}x{q.points} grid")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def write_sweep_figures(
    spec: SweepSpec, table: Mapping[str, np.ndarray], outdir: str | os.PathLike
) -> list[str]:
    """KPI-vs-parameter scatters for every kept KPI, plus heat maps for a 2-parameter grid."""
    outdir = Path(outdir)
    files = []
    for k in spec.kpis:
        f = outdir / f"{_fname(k)}_vs_parameters.png"
        plot_kpi_vs_parameters(spec, table, k, f)
        files.append(str(f.relative_to(outdir.parent)))
    if spec.design == "grid" and len(spec.parameters) == 2:
        for k in spec.kpis:
            f = outdir / f"heatmap_{_fname(k)}.png"
            plot_heatmap(spec, table, k, f)
            files.append(str(f.relative_to(outdir.parent)))
    return files


# --- autodiff sensitivities ----------------------------------------------------------------------


@dataclasses.dataclass
class Sensitivities:
    """Local sensitivities at one point: `values` (p,) of `names`, `kpi_values` (K,) of
    `kpis`, `jacobian` (K, p) = ∂KPI/∂param in KPI units per parameter unit, `elasticity`
    (K, p) = jacobian · p / KPI (NaN where |KPI| <= `kpi_tol`), `mode` ("jacfwd" | "jacrev"),
    `status` (int `Status` flags of the run at the point)."""

    names: list[str]
    kpis: list[str]
    values: np.ndarray
    kpi_values: np.ndarray
    jacobian: np.ndarray
    elasticity: np.ndarray
    mode: str
    status: int
    kpi_tol: float

    def ranked(self) -> list[dict[str, Any]]:
        """Rows (kpi, rank, parameter, value, kpi_value, derivative, elasticity), ranked per KPI
        by |elasticity| (undefined elasticities last, then by |derivative · value|)."""
        rows = []
        for k, kpi in enumerate(self.kpis):
            e = self.elasticity[k]
            key = [
                (
                    -abs(e[j]) if np.isfinite(e[j]) else math.inf,
                    -abs(self.jacobian[k, j] * self.values[j]),
                )
                for j in range(len(self.names))
            ]
            order = sorted(range(len(self.names)), key=lambda j: key[j])
            for rank, j in enumerate(order, 1):
                rows.append(
                    {
                        "kpi": kpi,
                        "kpi_unit": KPI_UNITS[kpi],
                        "rank": rank,
                        "parameter": self.names[j],
                        "value": float(self.values[j]),
                        "kpi_value": float(self.kpi_values[k]),
                        "derivative": float(self.jacobian[k, j]),
                        "elasticity": float(e[j]) if np.isfinite(e[j]) else None,
                    }
                )
        return rows


def _scalar_value(scenario, name: str) -> float:
    v = np.asarray(_params.get(scenario, name), dtype=float)
    if v.ndim and not np.all(v == v.reshape(-1)[0]):
        raise UserError(
            f"parameter {name!r} has different values per element {v.tolist()}; name one "
            f"element ({name}[0], ...)"
        )
    return float(v.reshape(-1)[0])


def jacobian_mode(n_params: int, n_kpis: int) -> str:
    """ "jacfwd" when n_params <= n_kpis (one forward-mode JVP per parameter, vmapped, and no
    stored trajectory), else "jacrev" (one reverse-mode VJP per KPI, residuals checkpointed
    per controller period)."""
    return "jacfwd" if n_params <= n_kpis else "jacrev"


def sensitivities(
    base,
    names: Sequence[str],
    sim_config=None,
    kpis: Sequence[str] | None = None,
    *,
    values: Sequence[float] | None = None,
    mode: str = "auto",
    kpi_tol: float = 1e-6,
) -> Sensitivities:
    """Jacobian of the KPIs w.r.t. the named parameters of ONE `Scenario` `base`, in one
    compiled call (see `jacobian_mode`), with normalised elasticities.

    `values`: the design point (default: the base scenario's values; a per-wheel leaf must
    then have equal elements). Units: the parameters' and KPIs' own (`KPI_UNITS`). Run under
    `jax.enable_x64(True)` (and build `base` there) for derivatives accurate to ~1e-8.
    """
    import jax
    import jax.numpy as jnp

    from tvsjax.simulate import SimConfig, simulate

    names = list(names)
    kpis = list(KPI_NAMES if kpis is None else kpis)
    for k in kpis:
        if k not in KPI_NAMES:
            raise UserError(f"unknown KPI {k!r}; known: {', '.join(KPI_NAMES)}")
    if not names:
        raise UserError("sensitivities: no parameters")
    sim_config = SimConfig() if sim_config is None else sim_config
    if values is None:
        values = [_scalar_value(base, n) for n in names]
    for n, v in zip(names, values, strict=True):
        _params.set(base, n, float(v))  # eager check: name, shape, finiteness
    if mode == "auto":
        mode = jacobian_mode(len(names), len(kpis))
    if mode not in ("jacfwd", "jacrev"):
        raise UserError(f"mode = {mode!r}: choose 'auto', 'jacfwd' or 'jacrev'")

    def f(theta, scen):
        res = simulate(apply_values(scen, names, theta), sim_config)
        y = jnp.stack([res.kpis[k] for k in kpis])
        return y, (y, res.status)

    jac = (jax.jacfwd if mode == "jacfwd" else jax.jacrev)(f, has_aux=True)
    theta = jnp.asarray(values, dtype=jnp.result_type(float))
    J, (y, status) = jax.device_get(jax.jit(jac)(theta, base))
    J = np.asarray(J, dtype=float)
    y = np.asarray(y, dtype=float)
    p = np.asarray(values, dtype=float)
    defined = np.abs(y) > kpi_tol
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(defined[:, None], J * p[None, :] / np.where(defined, y, 1.0)[:, None], np.nan)
    return Sensitivities(
        names=names,
        kpis=kpis,
        values=p,
        kpi_values=y,
        jacobian=J,
        elasticity=e,
        mode=mode,
        status=int(status),
        kpi_tol=kpi_tol,
    )


def spec_sensitivities(spec: SweepSpec, at: str = "base", **kw) -> Sensitivities:
    """`sensitivities` of a sweep spec's base run w.r.t. its parameters, at the base values
    (`at="base"`) or at the centre of the ranges (`at="center"`; geometric for log scales)."""
    with _x64(spec.job.simulation.x64):
        job = _config.build_job(spec.job)
        import jax

        base = jax.tree.map(lambda a: a[0], job.scenarios)
        if at == "base":
            values = None
        elif at == "center":
            values = [float(p.from_unit(np.asarray(0.5))) for p in spec.parameters]
        else:
            raise UserError(f"--at {at!r}: choose 'base' or 'center'")
        return sensitivities(base, spec.names, job.sim_config, spec.kpis, values=values, **kw)


def plot_tornado(sens: Sensitivities, kpi: str, path: str | os.PathLike) -> None:
    """Tornado chart of the elasticities of `kpi` (largest |e| on top)."""
    plt = _plt()
    k = sens.kpis.index(kpi)
    e = sens.elasticity[k]
    order = sorted(range(len(sens.names)), key=lambda j: abs(e[j]) if np.isfinite(e[j]) else -1)
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(order) + 1.6))
    vals = [e[j] if np.isfinite(e[j]) else 0.0 for j in order]
    colors = ["tab:blue" if v >= 0 else "tab:orange" for v in vals]
    ax.barh(range(len(order)), vals, color=colors)
    ax.set_yticks(range(len(order)), [sens.names[j] for j in order], fontsize=8)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel(f"elasticity of {kpi}: (dK/K) / (dp/p)")
    ax.set_title(f"{kpi} = {sens.kpi_values[k]:.4g} {KPI_UNITS[kpi]} ({sens.mode})", fontsize=9)
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def write_sensitivities(
    sens: Sensitivities, out: str | os.PathLike, meta: Mapping[str, Any] | None = None
) -> list[str]:
    """Write `sensitivities.json`, `sensitivities.csv` (the ranked table) and
    `figures/tornado_<kpi>.png` into `out`; returns the file names."""
    out = Path(out)
    rows = sens.ranked()
    files = ["sensitivities.json", "sensitivities.csv"]
    write_json(
        out / "sensitivities.json",
        {
            **(dict(meta) if meta else {}),
            "mode": sens.mode,
            "mode_rule": "jacfwd when #parameters <= #KPIs, else jacrev",
            "status": {"code": sens.status, "flags": status_flags(sens.status)},
            "kpi_tol": sens.kpi_tol,
            "point": dict(zip(sens.names, map(float, sens.values), strict=True)),
            "kpi_values": {k: float(v) for k, v in zip(sens.kpis, sens.kpi_values, strict=True)},
            "ranked": rows,
        },
    )
    with atomic_write(out / "sensitivities.csv", "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        keys = list(rows[0])
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r[k] is None else _cell(r[k]) for k in keys])
    for kpi in sens.kpis:
        f = f"figures/tornado_{_fname(kpi)}.png"
        plot_tornado(sens, kpi, out / f)
        files.append(f)
    return files
