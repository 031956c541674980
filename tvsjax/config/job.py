"""Parsing a simulation job (a TOML document) into a validated `Config`, and building the
stacked scenario batch of a `Config` (`build_job`). The format is described in
`tvsjax.config`."""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import re
import types
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from tvsjax import manoeuvres as _man
from tvsjax import params as _params
from tvsjax import schema
from tvsjax._errors import UserError
from tvsjax.config.rules import (
    BUILDER_ARG_RULES,
    CONTROLLER_RULES,
    MAX_DELAY,
    MAX_DURATION,
    MAX_RUNS,
    MIN_DURATION,
    NONNEG,
    SHARED_RULES,
    renamed_message,
)
from tvsjax.config.values import Rule, flatten, integer, number, reject_unknown, type_name
from tvsjax.config.values import table as as_table

SECTIONS = ("simulation", "car", "controller", "driver", "scenario", "ranges")
"""Top-level sections of a job file."""

ALLOCATIONS = ("differentiable", "exact", "equal")
"""Values of `simulation.allocation` (`tvsjax.controller.Allocation`)."""

SIMULATION_KEYS = (
    "duration", "allocation", "delay", "decimate", "noise", "x64", "device_chunk", "save_substeps"
)
"""Keys of the `[simulation]` section."""

SCENARIO_KEYS = ("kind", "name", "seed", "car", "controller", "driver")
"""Keys of a `[[scenario]]` table other than the builder's arguments."""

STATIC_KEYS = {
    "car": ("n_substeps", "integrator"),
    "controller": ("period", "preset", "power_row", "power_speed", "yaw_form",
                   "allocation_mode"),
    "driver": (),
}
"""Static (compile-time) settings, allowed in the global sections only."""

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,119}$")


# --- the validated configuration --------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Simulation:
    """The `[simulation]` section, resolved (`duration` [s] is always set after parsing)."""

    duration: float
    allocation: str = "differentiable"
    delay: float = 0.0
    decimate: int = 1
    noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    x64: bool = False
    device_chunk: int | None = None  # SimConfig.chunk; None: automatic
    save_substeps: bool | None = None  # SimConfig.save_substeps; None: automatic


@dataclasses.dataclass(frozen=True)
class Run:
    """One scenario after product expansion.

    `args`: the builder's keyword arguments, defaults filled in; `car`, `controller`,
    `driver`: this run's own overrides (applied after the global sections); `table`: index of
    the `[[scenario]]` table it came from; `duration` [s]: the manoeuvre's own length.
    """

    name: str
    kind: str
    args: Mapping[str, Any]
    car: Mapping[str, Any]
    controller: Mapping[str, Any]
    driver: Mapping[str, Any]
    seed: int
    table: int = dataclasses.field(compare=False)
    duration: float = dataclasses.field(compare=False)


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated simulation job: global overrides (parameter name -> value) and the runs."""

    simulation: Simulation
    car: Mapping[str, Any]
    controller: Mapping[str, Any]
    driver: Mapping[str, Any]
    runs: tuple[Run, ...]
    ranges: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    source: str = dataclasses.field(default="config", compare=False)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.runs]


class Job(NamedTuple):
    """What `simulate_batch` needs: `sim_config`, run `names`, stacked `scenarios`."""

    sim_config: Any
    names: list[str]
    scenarios: Any


def _override_value(v: Any, key: str) -> Any:
    """A number or a (nested) list of numbers, as floats."""
    if isinstance(v, list):
        if not v:
            raise UserError(f"{key}: empty list")
        return [_override_value(x, key) for x in v]
    return number(v, key)


# --- parameter trees with overrides ------------------------------------------------------------


def _rules(section: str) -> Mapping[str, Rule]:
    return {"car": SHARED_RULES, "controller": CONTROLLER_RULES, "driver": {}}[section]


def apply_overrides(tree, section: str, overrides: Mapping[str, Any], where: str,
                    widen: Mapping[str, tuple[float, float]] | None = None):  # fmt: skip
    """`tree` with the named overrides set one at a time, each range-checked; errors name
    `<where><name>`. Leaves declared with a unit and range on their field (`tvsjax.schema`) are
    checked against it (hard range, then plausible range unless `widen`ed: {name: (lo, hi)}
    from the job's `[ranges]`); other leaves against the rules of `tvsjax.config.rules`."""
    rules = _rules(section)
    widen = {} if widen is None else widen
    for name, value in overrides.items():
        key = f"{where}{name}"
        old = renamed_message(key, f"{section}.{name}")
        if old is not None:
            raise UserError(old)
        try:
            tree = _params.set(tree, name, value)
        except UserError as exc:
            raise UserError(f"{key}: {exc}") from None
        leaf = re.sub(r"\[\d+\]$", "", name)
        if schema.spec_for(tree, leaf) is not None:
            schema.check_tree(tree, where, widen, only=leaf, range_prefix=f"{section}.")
            continue
        rule = rules.get(leaf)
        if rule is not None:
            v = np.asarray(_params.get(tree, leaf))
            if not rule.ok(v):
                shown = f"{where}{leaf}" if leaf != name else key
                raise UserError(
                    f"{shown} = {v.tolist()} is outside the allowed range {rule.describe()}"
                )
    return tree


def _widen(ranges: Mapping[str, tuple[float, float]], section: str) -> dict:
    """The `[ranges]` entries of one section, keyed by the leaf name."""
    pre = section + "."
    return {k[len(pre) :]: v for k, v in ranges.items() if k.startswith(pre)}


def _ranges(d: Any) -> dict[str, tuple[float, float]]:
    """The `[ranges]` section: "car.mass" = [LO, HI] widens a parameter's plausible range (its
    allowed range stays)."""
    out: dict[str, tuple[float, float]] = {}
    for key, v in as_table(d, "ranges").items():
        section, dot, name = key.partition(".")
        if section not in ("car", "controller", "driver") or not dot or not name:
            raise UserError(
                f"ranges.{key}: expected \"car.NAME\", \"controller.NAME\" or \"driver.NAME\""
            )
        if not isinstance(v, list) or len(v) != 2:
            raise UserError(f"ranges.{key}: expected [LO, HI], got {v!r}")
        lo, hi = (number(x, f"ranges.{key}") for x in v)
        if not lo < hi:
            raise UserError(f"ranges.{key} = [{lo:g}, {hi:g}]: LO must be below HI")
        out[key] = (lo, hi)
    return out


def _base_trees(cfg_car, cfg_controller, cfg_driver, ranges=None):
    """(plant, controller, driver) with the static settings and global overrides applied."""
    from tvsjax.controller import ControllerParams
    from tvsjax.driver import DriverParams
    from tvsjax.dynamics import PlantParams

    car = dict(cfg_car)
    static = {k: car.pop(k) for k in STATIC_KEYS["car"] if k in car}
    try:
        plant = PlantParams.per22(**static)
    except UserError as exc:
        raise UserError(f"car.{next(iter(static))}: {exc}") from None
    ranges = {} if ranges is None else ranges
    plant = apply_overrides(plant, "car", car, "car.", _widen(ranges, "car"))
    ctl = dict(cfg_controller)
    static = {k: ctl.pop(k) for k in ("period", "power_row", "power_speed", "yaw_form",
                                      "allocation_mode") if k in ctl}
    cp = ControllerParams.preset(ctl.pop("preset", "per22"), **static)
    cp = apply_overrides(cp, "controller", ctl, "controller.", _widen(ranges, "controller"))
    dp = apply_overrides(DriverParams.default(), "driver", cfg_driver, "driver.",
                         _widen(ranges, "driver"))  # fmt: skip
    return plant, cp, dp


def _static_value(section: str, name: str, v: Any) -> Any:
    key = f"{section}.{name}"
    if name == "n_substeps":
        return integer(v, key, 1)
    if name == "integrator":
        from tvsjax.integrators import INTEGRATORS

        if v not in INTEGRATORS:
            raise UserError(f"{key} = {v!r}: choose one of {', '.join(INTEGRATORS)}")
        return v
    if name == "period":
        return number(v, key, Rule(0.0, 0.1))
    from tvsjax.allocator import POWER_ROWS
    from tvsjax.controller import ALLOCATION_MODES, POWER_SPEEDS, PRESETS, YAW_FORMS

    choices = {"preset": tuple(PRESETS), "power_row": POWER_ROWS, "power_speed": POWER_SPEEDS,
               "yaw_form": YAW_FORMS, "allocation_mode": ALLOCATION_MODES}[name]
    if v not in choices:
        raise UserError(f"{key} = {v!r}: choose one of {', '.join(choices)}")
    return v


def _overrides(d: Any, section: str, where: str, *, allow_static: bool) -> dict[str, Any]:
    out = {}
    for name, v in flatten(as_table(d, where.rstrip("."))).items():
        if name in STATIC_KEYS[section]:
            if not allow_static:
                raise UserError(
                    f"{where}{name}: a static setting (it fixes the compiled program); set it "
                    f"in the global [{section}] section for the whole batch"
                )
            out[name] = _static_value(section, name, v)
        else:
            out[name] = _override_value(v, f"{where}{name}")
    return out


# --- scenarios ----------------------------------------------------------------------------------


def _builder_params(kind: str) -> dict[str, inspect.Parameter]:
    return dict(inspect.signature(_man.BUILDERS[kind], eval_str=True).parameters)


def _builder_arg(v: Any, key: str, name: str, annotation: Any) -> Any:
    wants_bool = annotation is bool
    if isinstance(annotation, types.UnionType):
        wants_bool = bool in annotation.__args__
    if wants_bool:
        if not isinstance(v, bool):
            raise UserError(f"{key}: expected true or false, got {type_name(v)} ({v!r})")
        return v
    if annotation is str:
        if not isinstance(v, str):
            raise UserError(f"{key}: expected a string, got {type_name(v)} ({v!r})")
        return v
    rule = BUILDER_ARG_RULES.get(name, Rule(0.0, lo_closed=True) if name.startswith("t_") else None)
    return number(v, key, rule)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        stem = re.sub(r"[^A-Za-z0-9_.+=-]", "_", v.rsplit("/", 1)[-1])
        return stem[:40] or "builtin"
    return f"{v:g}"


def _expand_table(i: int, table: Any, used_seeds: int) -> list[Run]:
    where = f"scenario[{i}]"
    table = as_table(table, where)
    if "kind" not in table:
        raise UserError(f"{where}.kind: missing; choose one of {', '.join(_man.BUILDERS)}")
    kind = table["kind"]
    if not isinstance(kind, str) or kind not in _man.BUILDERS:
        raise UserError(f"{where}.kind = {kind!r}: choose one of {', '.join(_man.BUILDERS)}")
    bparams = _builder_params(kind)
    allowed = list(SCENARIO_KEYS) + list(bparams)
    reject_unknown(table, allowed, f"{where}.")
    name = table.get("name", f"{kind}_{i}")
    if not isinstance(name, str) or not _NAME.match(name):
        raise UserError(
            f"{where}.name = {name!r}: use letters, digits and _ . + = - (it names files), "
            "at most 120 characters"
        )
    seed = table.get("seed")
    if seed is not None:
        seed = integer(seed, f"{where}.seed", 0)
        if seed >= 2**32:
            raise UserError(f"{where}.seed = {seed} must be < 2**32")
    ov = {
        s: _overrides(table.get(s, {}), s, f"{where}.{s}.", allow_static=False)
        for s in ("car", "controller", "driver")
    }
    # builder arguments: scalars and lists (-> product)
    fixed: dict[str, Any] = {}
    swept: dict[str, list] = {}
    for p in bparams.values():
        if p.name not in table:
            if p.default is inspect.Parameter.empty:
                raise UserError(f"{where}.{p.name}: required for kind {kind!r}")
            continue
        key = f"{where}.{p.name}"
        v = table[p.name]
        if isinstance(v, list):
            if not v:
                raise UserError(f"{key}: an empty list makes no runs")
            swept[p.name] = [
                _builder_arg(x, f"{key}[{j}]", p.name, p.annotation) for j, x in enumerate(v)
            ]
        else:
            fixed[p.name] = _builder_arg(v, key, p.name, p.annotation)
    n = math.prod(len(v) for v in swept.values())
    if n > MAX_RUNS:
        raise UserError(f"{where}: the lists make {n} runs, more than {MAX_RUNS}")
    runs = []
    for combo in itertools.product(*swept.values()):
        args = dict(fixed)
        args.update(zip(swept, combo, strict=True))
        run_name = name + "".join(f"_{k}{_fmt(v)}" for k, v in zip(swept, combo, strict=True))
        m = _build_manoeuvre(kind, args, where)
        duration = round(float(m.duration), 6)  # float32 round-off out of names and files
        if duration < MIN_DURATION:
            raise UserError(
                f"{where}.duration = {duration:g} s: shorter than {MIN_DURATION:g} s (fewer than "
                "~7 controller periods of 15 ms), too short for any manoeuvre or KPI"
            )
        resolved = {}
        for p in bparams.values():  # fill the builder's defaults: the run is self-describing
            if p.name in args:
                resolved[p.name] = args[p.name]
            elif p.default is not None:  # None: computed by the builder (skidpad duration)
                resolved[p.name] = p.default
        for k, v in resolved.items():  # given or defaulted: an event must happen
            if k.startswith("t_") and isinstance(v, (int, float)) and v >= duration:
                how = "" if k in args else " (its default)"
                raise UserError(
                    f"{where}.{k} = {v:g} s{how} is not before the manoeuvre's end "
                    f"({duration:g} s); lengthen its duration or move the event"
                )
        runs.append(
            Run(
                name=run_name,
                kind=kind,
                args=resolved,
                car=ov["car"],
                controller=ov["controller"],
                driver=ov["driver"],
                seed=used_seeds + len(runs) if seed is None else seed,
                table=i,
                duration=duration,
            )
        )
    return runs


def _build_manoeuvre(kind: str, args: Mapping[str, Any], where: str):
    try:
        return _man.from_spec(kind, **args)
    except UserError as exc:
        desc = ", ".join(f"{k}={_fmt(v)}" for k, v in args.items())
        raise UserError(f"{where} ({kind}: {desc}): {exc}") from None


# --- parsing ------------------------------------------------------------------------------------


def _simulation(d: Any) -> dict[str, Any]:
    d = as_table(d, "simulation")
    reject_unknown(d, SIMULATION_KEYS, "simulation.")
    out: dict[str, Any] = {}
    if "duration" in d:
        out["duration"] = number(d["duration"], "simulation.duration", Rule(0.0, MAX_DURATION))
    if "allocation" in d:
        a = d["allocation"]
        if a not in ALLOCATIONS:
            raise UserError(
                f"simulation.allocation = {a!r}: choose one of {', '.join(ALLOCATIONS)}"
            )
        out["allocation"] = a
    if "delay" in d:
        out["delay"] = number(d["delay"], "simulation.delay", Rule(0.0, MAX_DELAY, True))
    if "decimate" in d:
        out["decimate"] = integer(d["decimate"], "simulation.decimate", 1)
    if "noise" in d:
        nz = d["noise"]
        if not isinstance(nz, list) or len(nz) != 4:
            raise UserError(
                "simulation.noise: expected 4 standard deviations [speed m/s, yaw rate rad/s, "
                f"wheel speed rad/s, acceleration m/s^2], got {nz!r}"
            )
        out["noise"] = tuple(
            number(x, f"simulation.noise[{j}]", NONNEG) for j, x in enumerate(nz)
        )
    for key in ("x64", "save_substeps"):
        if key in d:
            if not isinstance(d[key], bool):
                raise UserError(f"simulation.{key}: expected true or false, got {d[key]!r}")
            out[key] = d[key]
    if "device_chunk" in d:
        out["device_chunk"] = integer(d["device_chunk"], "simulation.device_chunk", 0)
    return out


def parse_config(doc: Mapping[str, Any], source: str = "config") -> Config:
    """Validate a job document (a dict as read from TOML) into a `Config`.

    Builds every parameter tree and manoeuvre once, so that anything that would fail later
    fails here, with a `UserError` naming the key. `source` (a file name) prefixes messages.
    """
    try:
        return _parse(doc, source)
    except UserError as exc:
        raise UserError(f"{source}: {exc}") from None


def _parse(doc: Mapping[str, Any], source: str) -> Config:
    doc = as_table(dict(doc), "the document")
    bad = [k for k in doc if k not in SECTIONS]
    if bad:
        raise UserError(f"[{bad[0]}]: unknown section; allowed: {', '.join(SECTIONS)}")
    sim = _simulation(doc.get("simulation", {}))
    ranges = _ranges(doc.get("ranges", {}))
    glob = {
        s: _overrides(doc.get(s, {}), s, f"{s}.", allow_static=True)
        for s in ("car", "controller", "driver")
    }
    tables = doc.get("scenario")
    if tables is None or tables == []:
        raise UserError(
            "scenario: no [[scenario]] tables; add at least one (kind = one of "
            f"{', '.join(_man.BUILDERS)})"
        )
    if not isinstance(tables, list):
        raise UserError("scenario: expected an array of tables; write [[scenario]], not [scenario]")
    runs: list[Run] = []
    for i, t in enumerate(tables):
        runs += _expand_table(i, t, len(runs))
        if len(runs) > MAX_RUNS:
            raise UserError(f"scenario[{i}]: more than {MAX_RUNS} runs in all")
    seen: dict[str, int] = {}
    for r in runs:
        if r.name in seen:
            raise UserError(
                f"scenario[{r.table}].name: run name {r.name!r} is also made by "
                f"scenario[{seen[r.name]}]; names must be unique"
            )
        seen[r.name] = r.table
    longest = max(runs, key=lambda r: r.duration)
    if "duration" in sim and sim["duration"] < longest.duration - 1e-9:
        raise UserError(
            f"simulation.duration = {sim['duration']:g} s is shorter than run {longest.name!r} "
            f"({longest.duration:g} s); shorten that manoeuvre (its duration key) or omit "
            "simulation.duration (default: the longest manoeuvre)"
        )
    sim.setdefault("duration", longest.duration)
    cfg = Config(
        simulation=Simulation(**sim),
        car=glob["car"],
        controller=glob["controller"],
        driver=glob["driver"],
        runs=tuple(runs),
        ranges=ranges,
        source=source,
    )
    _check_trees(cfg)
    return cfg


def _check_trees(cfg: Config) -> None:
    """Build every distinct parameter tree once (overrides checked, errors name the key)."""
    base = _base_trees(cfg.car, cfg.controller, cfg.driver, cfg.ranges)
    done = set()
    for r in cfg.runs:
        k = _overrides_key(r)
        if k not in done:
            _run_trees(base, r, cfg.ranges)
            done.add(k)


def _overrides_key(r: Run):
    return repr(
        (r.table, sorted(r.car.items()), sorted(r.controller.items()), sorted(r.driver.items()))
    )


def _run_trees(base, r: Run, ranges=None):
    plant, cp, dp = base
    where = f"scenario[{r.table}]."
    ranges = {} if ranges is None else ranges
    plant = apply_overrides(plant, "car", r.car, where + "car.", _widen(ranges, "car"))
    cp = apply_overrides(cp, "controller", r.controller, where + "controller.",
                         _widen(ranges, "controller"))  # fmt: skip
    dp = apply_overrides(dp, "driver", r.driver, where + "driver.", _widen(ranges, "driver"))
    return plant, cp, dp


# --- building the batch -------------------------------------------------------------------------


def build_job(cfg: Config) -> Job:
    """The `SimConfig`, run names and stacked `Scenario` batch of a validated `Config`.

    Arrays take the current JAX float dtype: call it inside `jax.enable_x64(True)` when
    `cfg.simulation.x64` is set. Runs with the same overrides share their parameter trees.
    """
    import jax
    import jax.numpy as jnp

    from tvsjax.controller import Allocation
    from tvsjax.simulate import Scenario, SimConfig

    s = cfg.simulation
    sim_config = SimConfig(
        duration=s.duration,
        allocation=Allocation(s.allocation),
        delay=s.delay,
        noise=tuple(s.noise),
        decimate=s.decimate,
        chunk=s.device_chunk,
        save_substeps=s.save_substeps,
    )
    base = _base_trees(cfg.car, cfg.controller, cfg.driver, cfg.ranges)
    cache: dict[str, Any] = {}
    scenarios = []
    for r in cfg.runs:
        k = _overrides_key(r)
        if k not in cache:
            cache[k] = _run_trees(base, r, cfg.ranges)
        plant, cp, dp = cache[k]
        m = _build_manoeuvre(r.kind, r.args, f"scenario[{r.table}]")
        scenarios.append(
            Scenario(
                plant=plant,
                controller=cp,
                driver=dp,
                manoeuvre=m,
                seed=jnp.asarray(r.seed, dtype=jnp.uint32),
            )
        )
    # device_put, not jnp.asarray: the same arrays (the float dtype canonicalised, uncommitted,
    # not weakly typed), without the identity program jnp.asarray compiles for every new shape
    # of a NumPy input (jax 0.10's `lax.stage`; ~20-60 ms each, 12 leaf shapes a job)
    stacked = jax.tree.map(
        lambda *xs: jax.device_put(np.stack([np.asarray(x) for x in xs])), *scenarios
    )
    return Job(sim_config, cfg.names, stacked)
