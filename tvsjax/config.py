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

[car]                       # tvsjax.dynamics.PlantParams by parameter name (tvsjax.params)
mass = 296.0
"tire.lambda_mux" = 1.0     # or, unquoted, a nested table: tire.lambda_mux = 1.0
mu_road = 0.6               # one value for all wheels or 4 (FL, FR, RL, RR)

[controller]                # tvsjax.controller.ControllerParams (p_gain, yaw_rmax, ...)
[driver]                    # tvsjax.driver.DriverParams (kp, ki, ...)

[[scenario]]                # one table per manoeuvre (or family of manoeuvres)
kind = "constant_velocity_turn"     # a key of tvsjax.manoeuvres.BUILDERS
name = "cvt"                # optional, unique; default "<kind>_<table index>"
speed = [6.0, 9.0, 12.0]    # builder arguments; a LIST makes one run per value
steer_deg = 60.0
seed = 0                    # optional noise seed (default: the run's index in the batch)
car.mass = 310.0            # optional per-scenario overrides (car. / controller. / driver.)
```

List-valued builder arguments expand into the cartesian product of all of them; each run is
named `<name>_<key><value>...` (e.g. `cvt_speed6`, `cvt_speed9`, ...). Override values are
values, never products (a list there is a per-wheel or per-knot vector). The static settings
`car.n_substeps`, `car.integrator` and `controller.period` fix the compiled program, so they
are allowed in the global `[car]` / `[controller]` sections only.

The range checks: `PlantParams.check()` for the car, the rules in `CONTROLLER_RULES`,
`DRIVER_RULES` and `SHARED_RULES` (gains >= 0, physical sizes > 0, efficiencies in (0, 1],
spline knots increasing) for the rest, and for the manoeuvres `BUILDER_ARG_RULES` plus the
builder's own checks.

API: `parse_config(doc)` (a dict as read from TOML), `load_config(path)`, `default_config()`,
`dump_config(cfg)` (the RESOLVED config: products expanded, builder defaults filled in, the
duration resolved; loading it gives back an equal `Config`), and `build_job(cfg)` ->
`Job(sim_config, names, scenarios)` with the scenarios stacked along a leading batch axis for
`tvsjax.simulate.simulate_batch`.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import os
import re
import tomllib
import types
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from tvsjax import manoeuvres as _man
from tvsjax import params as _params
from tvsjax._errors import UserError

SECTIONS = ("simulation", "car", "controller", "driver", "scenario")
"""Top-level sections of a job file."""

ALLOCATIONS = ("differentiable", "exact", "equal")
"""Values of `simulation.allocation` (`tvsjax.controller.Allocation`)."""

SIMULATION_KEYS = ("duration", "allocation", "delay", "decimate", "noise", "x64")
"""Keys of the `[simulation]` section."""

SCENARIO_KEYS = ("kind", "name", "seed", "car", "controller", "driver")
"""Keys of a `[[scenario]]` table other than the builder's arguments."""

STATIC_KEYS = {
    "car": ("n_substeps", "integrator"),
    "controller": ("period", "preset", "power_row", "yaw_form"),
    "driver": (),
}
"""Static (compile-time) settings, allowed in the global sections only."""

MAX_DELAY = 0.5
"""Largest accepted sensor-to-motor delay [s]."""
MAX_DURATION = 3600.0
"""Largest accepted simulated time [s]."""
MAX_RUNS = 100_000
"""Largest accepted number of runs after product expansion."""

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,119}$")


@dataclasses.dataclass(frozen=True)
class Rule:
    """Allowed range of a parameter's values: lo < v (or lo <= v if `lo_closed`), v <= hi;
    `increasing`: the values must be strictly increasing (spline knots)."""

    lo: float | None = None
    hi: float | None = None
    lo_closed: bool = False
    increasing: bool = False

    def describe(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        s = f"{'[' if self.lo_closed else '('}{lo}, {hi}]"
        return s + (", strictly increasing" if self.increasing else "")

    def ok(self, v: np.ndarray) -> bool:
        v = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(v)):
            return False
        if self.lo is not None and np.any(v < self.lo if self.lo_closed else v <= self.lo):
            return False
        if self.hi is not None and np.any(v > self.hi):
            return False
        return not (self.increasing and np.any(np.diff(np.reshape(v, (-1,))) <= 0))


_POS = Rule(0.0)
_NONNEG = Rule(0.0, lo_closed=True)
_FRACTION = Rule(0.0, 1.0, lo_closed=True)

SHARED_RULES = {
    "geometry.lf": _POS,
    "geometry.lr": _POS,
    "geometry.sf": _POS,
    "geometry.sr": _POS,
    "steering.slope": _POS,
    "tire.lambda_mux": _POS,
    "tire.lambda_muy": _POS,
    "tire.c_fz": Rule(0.0, lo_closed=True, increasing=True),
    "tire.c_val": _NONNEG,
}
"""Rules for the sub-models that the car and the controller both carry."""

CONTROLLER_RULES = {
    "p_gain": _NONNEG,
    "i_gain": _NONNEG,
    "t_gain": _NONNEG,
    "yaw_v": Rule(0.0, lo_closed=True, increasing=True),
    "yaw_rmax": _POS,
    "ku": _NONNEG,
    "j_z": _POS,
    "r_eff": _POS,
    "gear_ratio": _POS,
    "c_t2f": _POS,
    "eta_m": Rule(0.0, 1.0),
    "p_motor": _POS,
    "t_motor": _POS,
    "omega_regen_min": _NONNEG,
    "p_batt": _POS,
    "p_regen": _NONNEG,
    "tau_motor": _NONNEG,
    "k_limit": _POS,
    "mu_factor_y": _POS,
    "mu_factor_x": _POS,
    "brake_coef": _NONNEG,
    "mass": _POS,
    "cog_height": _NONNEG,
    "rho_air": _POS,
    "roll_split_front": _FRACTION,
    "yaw_mu_v": Rule(0.0, lo_closed=True, increasing=True),
    "yaw_mu": _POS,
    "yaw_c": _POS,
    "yaw_sharpness": _NONNEG,
    **SHARED_RULES,
}
"""Allowed ranges of `ControllerParams` leaves (`cla` and the tire polynomials: any finite)."""

DRIVER_RULES = {
    "kp": _NONNEG,
    "ki": _NONNEG,
    "brake_pressure_max": _POS,
    "wheelbase": _POS,
    "steering.slope": _POS,
}
"""Allowed ranges of `DriverParams` leaves."""

BUILDER_ARG_RULES = {
    "speed": Rule(0.0, 40.0, lo_closed=True),
    "v_start": Rule(0.0, 40.0, lo_closed=True),
    "duration": Rule(0.0, MAX_DURATION),
    "ramp_time": _POS,
    "step_time": _POS,
    "rise": _POS,
    "freq": _POS,
    "cycles": _POS,
    "laps": _POS,
    "radius": _POS,
    "rate_deg_s": _POS,
    "max_deg": _POS,
    "dwell": _NONNEG,
    "mu_low": Rule(0.0, 2.0),
}
"""Ranges of manoeuvre builder arguments [m/s, s, Hz, m, deg/s, deg]; keys starting with `t_`
(event times [s]) must be >= 0 and before the manoeuvre's end."""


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
    source: str = dataclasses.field(default="config", compare=False)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.runs]


class Job(NamedTuple):
    """What `simulate_batch` needs: `sim_config`, run `names`, stacked `scenarios`."""

    sim_config: Any
    names: list[str]
    scenarios: Any


# --- value checks -----------------------------------------------------------------------------


def _type_name(v: Any) -> str:
    return {bool: "a boolean", str: "a string", list: "a list", dict: "a table"}.get(
        type(v), type(v).__name__
    )


def _number(v: Any, key: str, rule: Rule | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise UserError(f"{key}: expected a number, got {_type_name(v)} ({v!r})")
    v = float(v)
    if not math.isfinite(v):
        raise UserError(f"{key}: must be finite, got {v}")
    if rule is not None and not rule.ok(np.asarray(v)):
        raise UserError(f"{key} = {v:g} is outside the allowed range {rule.describe()}")
    return v


def _integer(v: Any, key: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise UserError(f"{key}: expected an integer, got {_type_name(v)} ({v!r})")
    if v < lo:
        raise UserError(f"{key} = {v} must be >= {lo}")
    return v


def _table(v: Any, key: str) -> dict:
    if not isinstance(v, dict):
        raise UserError(f"{key}: expected a table, got {_type_name(v)} ({v!r})")
    return v


def _unknown(keys, allowed, where: str) -> None:
    bad = [k for k in keys if k not in allowed]
    if bad:
        raise UserError(f"{where}{bad[0]}: unknown key; allowed: {', '.join(allowed)}")


def _flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables -> dotted parameter names ({"tire": {"a": 1}} -> {"tire.a": 1})."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _override_value(v: Any, key: str) -> Any:
    """A number or a (nested) list of numbers, as floats."""
    if isinstance(v, list):
        if not v:
            raise UserError(f"{key}: empty list")
        return [_override_value(x, key) for x in v]
    return _number(v, key)


# --- parameter trees with overrides ------------------------------------------------------------


def _rules(section: str) -> Mapping[str, Rule]:
    return {"car": SHARED_RULES, "controller": CONTROLLER_RULES, "driver": DRIVER_RULES}[section]


def _apply_overrides(tree, section: str, overrides: Mapping[str, Any], where: str):
    """`tree` with the named overrides set one at a time, each range-checked; errors name
    `<where><name>`."""
    rules = _rules(section)
    for name, value in overrides.items():
        key = f"{where}{name}"
        try:
            tree = _params.set(tree, name, value)
        except UserError as exc:
            raise UserError(f"{key}: {exc}") from None
        leaf = re.sub(r"\[\d+\]$", "", name)
        rule = rules.get(leaf)
        if rule is not None:
            v = np.asarray(_params.get(tree, leaf))
            if not rule.ok(v):
                shown = f"{where}{leaf}" if leaf != name else key
                raise UserError(
                    f"{shown} = {v.tolist()} is outside the allowed range {rule.describe()}"
                )
        if section == "car":
            try:
                tree.check()
            except UserError as exc:
                raise UserError(f"{key}: {exc}") from None
    return tree


def _base_trees(cfg_car, cfg_controller, cfg_driver):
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
    plant = _apply_overrides(plant, "car", car, "car.")
    ctl = dict(cfg_controller)
    static = {k: ctl.pop(k) for k in ("period", "power_row", "yaw_form") if k in ctl}
    cp = ControllerParams.preset(ctl.pop("preset", "per22"), **static)
    cp = _apply_overrides(cp, "controller", ctl, "controller.")
    dp = _apply_overrides(DriverParams.default(), "driver", cfg_driver, "driver.")
    return plant, cp, dp


def _static_value(section: str, name: str, v: Any) -> Any:
    key = f"{section}.{name}"
    if name == "n_substeps":
        return _integer(v, key, 1)
    if name == "integrator":
        from tvsjax.dynamics import INTEGRATORS

        if v not in INTEGRATORS:
            raise UserError(f"{key} = {v!r}: choose one of {', '.join(INTEGRATORS)}")
        return v
    if name == "period":
        return _number(v, key, Rule(0.0, 0.1))
    from tvsjax.allocator import POWER_ROWS
    from tvsjax.controller import PRESETS, YAW_FORMS

    choices = {"preset": tuple(PRESETS), "power_row": POWER_ROWS, "yaw_form": YAW_FORMS}[name]
    if v not in choices:
        raise UserError(f"{key} = {v!r}: choose one of {', '.join(choices)}")
    return v


def _overrides(d: Any, section: str, where: str, *, allow_static: bool) -> dict[str, Any]:
    out = {}
    for name, v in _flatten(_table(d, where.rstrip("."))).items():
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
            raise UserError(f"{key}: expected true or false, got {_type_name(v)} ({v!r})")
        return v
    rule = BUILDER_ARG_RULES.get(name, Rule(0.0, lo_closed=True) if name.startswith("t_") else None)
    return _number(v, key, rule)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return f"{v:g}"


def _expand_table(i: int, table: Any, used_seeds: int) -> list[Run]:
    where = f"scenario[{i}]"
    table = _table(table, where)
    if "kind" not in table:
        raise UserError(f"{where}.kind: missing; choose one of {', '.join(_man.BUILDERS)}")
    kind = table["kind"]
    if not isinstance(kind, str) or kind not in _man.BUILDERS:
        raise UserError(f"{where}.kind = {kind!r}: choose one of {', '.join(_man.BUILDERS)}")
    bparams = _builder_params(kind)
    allowed = list(SCENARIO_KEYS) + list(bparams)
    _unknown(table, allowed, f"{where}.")
    name = table.get("name", f"{kind}_{i}")
    if not isinstance(name, str) or not _NAME.match(name):
        raise UserError(
            f"{where}.name = {name!r}: use letters, digits and _ . + = - (it names files), "
            "at most 120 characters"
        )
    seed = table.get("seed")
    if seed is not None:
        seed = _integer(seed, f"{where}.seed", 0)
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
        for k, v in args.items():
            if k.startswith("t_") and v >= duration:
                raise UserError(
                    f"{where}.{k} = {v:g} s is not before the manoeuvre's end ({duration:g} s); "
                    "lengthen its duration or move the event"
                )
        resolved = {}
        for p in bparams.values():  # fill the builder's defaults: the run is self-describing
            if p.name in args:
                resolved[p.name] = args[p.name]
            elif p.default is not None:  # None: computed by the builder (skidpad duration)
                resolved[p.name] = p.default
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
    d = _table(d, "simulation")
    _unknown(d, SIMULATION_KEYS, "simulation.")
    out: dict[str, Any] = {}
    if "duration" in d:
        out["duration"] = _number(d["duration"], "simulation.duration", Rule(0.0, MAX_DURATION))
    if "allocation" in d:
        a = d["allocation"]
        if a not in ALLOCATIONS:
            raise UserError(
                f"simulation.allocation = {a!r}: choose one of {', '.join(ALLOCATIONS)}"
            )
        out["allocation"] = a
    if "delay" in d:
        out["delay"] = _number(d["delay"], "simulation.delay", Rule(0.0, MAX_DELAY, True))
    if "decimate" in d:
        out["decimate"] = _integer(d["decimate"], "simulation.decimate", 1)
    if "noise" in d:
        nz = d["noise"]
        if not isinstance(nz, list) or len(nz) != 4:
            raise UserError(
                "simulation.noise: expected 4 standard deviations [speed m/s, yaw rate rad/s, "
                f"wheel speed rad/s, acceleration m/s^2], got {nz!r}"
            )
        out["noise"] = tuple(
            _number(x, f"simulation.noise[{j}]", _NONNEG) for j, x in enumerate(nz)
        )
    if "x64" in d:
        if not isinstance(d["x64"], bool):
            raise UserError(f"simulation.x64: expected true or false, got {d['x64']!r}")
        out["x64"] = d["x64"]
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
    doc = _table(dict(doc), "the document")
    bad = [k for k in doc if k not in SECTIONS]
    if bad:
        raise UserError(f"[{bad[0]}]: unknown section; allowed: {', '.join(SECTIONS)}")
    sim = _simulation(doc.get("simulation", {}))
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
        source=source,
    )
    _check_trees(cfg)
    return cfg


def _check_trees(cfg: Config) -> None:
    """Build every distinct parameter tree once (overrides checked, errors name the key)."""
    base = _base_trees(cfg.car, cfg.controller, cfg.driver)
    done = set()
    for r in cfg.runs:
        k = _overrides_key(r)
        if k not in done:
            _run_trees(base, r)
            done.add(k)


def _overrides_key(r: Run):
    return repr(
        (r.table, sorted(r.car.items()), sorted(r.controller.items()), sorted(r.driver.items()))
    )


def _run_trees(base, r: Run):
    plant, cp, dp = base
    where = f"scenario[{r.table}]."
    plant = _apply_overrides(plant, "car", r.car, where + "car.")
    cp = _apply_overrides(cp, "controller", r.controller, where + "controller.")
    dp = _apply_overrides(dp, "driver", r.driver, where + "driver.")
    return plant, cp, dp


def load_config(path: str | os.PathLike) -> Config:
    """Read and validate a TOML job file (`UserError` for a missing file, bad TOML, bad keys)."""
    return parse_config(load_document(path), source=os.fspath(path))


def load_document(path: str | os.PathLike) -> dict[str, Any]:
    """The raw TOML document of a job file (for editing before `parse_config`)."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None


# --- the default job ----------------------------------------------------------------------------

DEFAULT_TOML = """\
# tvsjax simulation job: the PER22 car, controller and driver on a batch of manoeuvres.
# Run it with:   tvsjax simulate THIS_FILE.toml --out runs/NAME [--compare-baseline]
# Units are SI (m, s, kg, N, rad) except keys ending in _deg (degrees).

[simulation]
# duration = 20.0              # [s] simulated time; default: the longest manoeuvre
allocation = "differentiable"  # "differentiable" (TV) | "exact" (qpsolvers, slow) | "equal" (no TV)
delay = 0.0                    # [s] sensor-to-motor delay (PER's simulations used 0.022)
decimate = 1                   # keep every k-th 15 ms controller step in the time series
noise = [0.0, 0.0, 0.0, 0.0]   # sensor noise std: speed [m/s], yaw rate [rad/s],
                               #   wheel speed [rad/s], acceleration [m/s^2]
x64 = false                    # float64 (slower)

[car]           # plant overrides by name (tvsjax.dynamics.PlantParams), for example:
# mass = 296.0                 # [kg] including the driver
# mu_road = 0.6667             # road friction scale; one value or 4 (FL, FR, RL, RR)
# "tire.lambda_muy" = 1.0
# n_substeps = 6               # static: integrator substeps per 15 ms

[controller]    # overrides on tvsjax.controller.ControllerParams, for example:
# p_gain = 30.0                # [1/s]
# yaw_rmax = [1.34, 1.34, 1.34, 1.66, 1.14, 1.24, 0.754, 0.849, 0.85, 0.85]  # [rad/s] at yaw_v

[driver]        # overrides on tvsjax.driver.DriverParams (kp, ki, brake_pressure_max, ...)

# One [[scenario]] table per manoeuvre; kind is a key of tvsjax.manoeuvres.BUILDERS and the
# other keys are that builder's arguments. A list makes one run per value (cartesian product
# over all list-valued keys), named <name>_<key><value>. Per-scenario overrides: car.X,
# controller.X, driver.X.

[[scenario]]                   # PER's Simulink study: steering ramp at 3 s, 20 s
kind = "constant_velocity_turn"
name = "cvt"
speed = [9.0, 15.0, 21.0]      # [m/s]
steer_deg = 60.0               # steering-wheel angle [deg], > 0 right turn
t_ramp = 3.0                   # [s]
duration = 20.0                # [s]

[[scenario]]
kind = "step_steer"
name = "step_steer"
speed = 15.0
steer_deg = 45.0

[[scenario]]                   # FS skidpad centre line, 2 laps, path-following driver
kind = "skidpad"
name = "skidpad"
speed = 11.0

[[scenario]]                   # FS acceleration from rest, full pedal
kind = "acceleration"
name = "acceleration"

[[scenario]]
kind = "braking"
name = "braking"
speed = 20.0
# car.mu_road = 0.5            # e.g. a wet-road variant of this scenario only
"""
"""The default job (`tvsjax config show`), with comments."""


def default_document() -> dict[str, Any]:
    """The default job as a TOML document (dict)."""
    return tomllib.loads(DEFAULT_TOML)


def default_config() -> Config:
    """The default PER22 batch: constant-velocity turns at 9, 15 and 21 m/s, a step steer,
    the skidpad, acceleration and braking, with the TV controller."""
    return parse_config(default_document(), source="default config")


# --- writing ------------------------------------------------------------------------------------


def to_document(cfg: Config) -> dict[str, Any]:
    """The RESOLVED document of a `Config`: every run its own `[[scenario]]` table (products
    expanded, builder defaults and the duration filled in), so loading it reproduces `cfg`."""
    sim = dataclasses.asdict(cfg.simulation)
    sim["noise"] = list(sim["noise"])
    doc: dict[str, Any] = {
        "simulation": sim,
        "car": dict(cfg.car),
        "controller": dict(cfg.controller),
        "driver": dict(cfg.driver),
    }
    scen = []
    for r in cfg.runs:
        t: dict[str, Any] = {"kind": r.kind, "name": r.name, "seed": r.seed, **r.args}
        for s in ("car", "controller", "driver"):
            if getattr(r, s):
                t[s] = dict(getattr(r, s))
        scen.append(t)
    doc["scenario"] = scen
    return doc


def dump_config(cfg: Config, header: str | None = None) -> str:
    """The resolved configuration as TOML text (optional `header` comment lines first)."""
    import tomli_w

    text = tomli_w.dumps(to_document(cfg))
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + "\n" + text
    return text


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
    )
    base = _base_trees(cfg.car, cfg.controller, cfg.driver)
    cache: dict[str, Any] = {}
    scenarios = []
    for r in cfg.runs:
        k = _overrides_key(r)
        if k not in cache:
            cache[k] = _run_trees(base, r)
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
    stacked = jax.tree.map(
        lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *scenarios
    )
    return Job(sim_config, cfg.names, stacked)
