"""The sweep spec: `[sweep]`, `[[parameter]]` and the base job, parsed and validated before
anything compiles (see `tvsjax.sweep` for the format).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from tvsjax import config as _config
from tvsjax import params as _params
from tvsjax import schema
from tvsjax._errors import UserError
from tvsjax.config import integer, number, reject_unknown
from tvsjax.config.rules import renamed_message
from tvsjax.kpis import KPI_NAMES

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
    "plant.geometry.lf": "m",
    "plant.geometry.lr": "m",
    "plant.geometry.sf": "m",
    "plant.geometry.sr": "m",
    "plant.tire.lambda_mux": "-",
    "plant.tire.lambda_muy": "-",
    "controller.tire.lambda_mux": "-",
    "controller.tire.lambda_muy": "-",
    "manoeuvre.v0": "m/s",
    "manoeuvre.mu_road": "-",
    "manoeuvre.duration": "s",
    "manoeuvre.t_event": "s",
}
"""Units of common parameters whose fields do not declare a unit yet (declared ones come from
their field, `tvsjax.schema.unit_of`; an indexed name "x[i]" has the unit of "x"). A spec's
`unit` for a known name must match; for other names it is free, informational text. Values
are SI as in the parameter pytrees and are never converted."""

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
    reject_unknown(doc, SECTIONS, "")
    sw = doc.get("sweep")
    if not isinstance(sw, Mapping):
        raise UserError(f"[sweep]: missing section (keys: {', '.join(SWEEP_KEYS)})")
    reject_unknown(sw, SWEEP_KEYS, "sweep.")
    design = sw.get("design", "sobol")
    if design not in DESIGNS:
        raise UserError(f"sweep.design = {design!r}: choose one of {', '.join(DESIGNS)}")
    seed = integer(sw.get("seed", 0), "sweep.seed", 0, 2**32 - 1)
    chunk = integer(sw.get("chunk", DEFAULT_CHUNK), "sweep.chunk", 1, MAX_CHUNK)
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
        n = integer(sw["n"], "sweep.n", 1, MAX_POINTS)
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
    reject_unknown(t, PARAMETER_KEYS, f"{where}.")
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
    old = renamed_message(f"{where}.name", name)
    if old is not None:
        raise UserError(old)
    try:
        _params.get(base, name)
    except UserError as exc:
        raise UserError(f"{where}.name: {exc}") from None
    for k in ("min", "max"):
        if k not in t:
            raise UserError(f"{where}.{k}: missing")
    lo = number(t["min"], f"{where}.min")
    hi = number(t["max"], f"{where}.max")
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
    known = schema.unit_of(base, name) or KNOWN_UNITS.get(_unit_key(name))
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
        points = integer(t["points"], f"{where}.points", 2, MAX_POINTS)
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
            _config.apply_overrides(tree, _SECTION_OF[group], {rest: v}, f"{key}: {group}.")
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


def plain_document(doc: Any) -> Any:
    """A TOML document as plain dicts/lists (tomllib's types pickle, but be explicit)."""
    if isinstance(doc, Mapping):
        return {k: plain_document(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [plain_document(v) for v in doc]
    return doc
