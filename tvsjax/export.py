r"""Export a tuned controller into the controller's own configuration (TVS_SPEC 9).

PER's controller reads its constants from a MATLAB script, `startup.m`, run before the Simulink
model is simulated or generated to C. `to_matlab` writes the same names in the same form, so each
line replaces the corresponding line of the team's script: the gains `P`, `I`, `T` as plain
assignments, every other constant as `name = Simulink.Parameter(value);`, each with a comment
`% description [size][unit]`. `to_c_header`, `to_json` and `to_toml` write the same values for C
code and for tools; every format carries a provenance block (package version, git commit,
config hash, date, training/held-out objective, validation verdict).

The correspondence between PER's names and `ControllerParams` fields is the table `PER_NAMES`
(one `PerName` per exported name). Its shapes follow `startup.m`: `s = [s_f s_r]`,
`l = [l_f l_r]`, `motor_limit_torque = [-T_max T_max]`, `motor_limit_power` and
`motor_efficiency` as four equal values (tvsjax has one value for all motors), `A1` =
`tire.kx_coef[0]` and so on. Values that `startup.m` does not have are exported under
names chosen here, listed in `TVSJAX_ONLY`; `gearbox_efficiency` is written with PER's value
but is no tvsjax parameter (tvsjax folds it into `T2F`), and reading it back checks nothing.

Numbers are written with Python's `repr` of the float64 value (shortest decimal that parses
back to the same double), so every format parses back to exactly the same numbers:
`read_matlab` and `read_c_header` (readers for the subset these writers produce, not general
MATLAB or C parsers) and `controller_from_per` invert the text formats, `controller_from_export`
the JSON/TOML documents.

Input is a tuning run directory (written by `tvsjax tune`): `RUN_DIR/result.json` with
`{"format": "tvsjax-tune-result", "version": 1, "finished": true, "controller": {dotted leaf
name: value}, "baseline_controller": {...}, "provenance": {...}, "objective": {...},
"verdict": {...}}`. `load_result` checks it; an unfinished run (no `result.json`) is refused.
Controllers are built in float64 (`jax.enable_x64` around construction only) so that a value
stored in float64 is exported unchanged even when JAX runs in float32.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np

from tvsjax import params as _params
from tvsjax._errors import UserError
from tvsjax._io import write_text
from tvsjax.controller import ControllerParams

RESULT_FORMAT = "tvsjax-tune-result"
RESULT_VERSION = 1
EXPORT_FORMAT = "tvsjax-controller-export"
EXPORT_VERSION = 1

FORMATS = ("matlab", "c", "json", "toml")
DEFAULT_FILENAMES = {
    "matlab": "startup_tvsjax.m",
    "c": "tvs_params.h",
    "json": "tvs_params.json",
    "toml": "tvs_params.toml",
}
C_PREFIX = "TVS_"
"""Prefix of every C identifier (`TVS_P`, `TVS_max_yaw_field`): PER's one-letter names (`s`,
`l`, `a`...) would collide with anything in a C translation unit."""

PERIOD = "period"
"""Name of the static controller period in `ControllerParams` (PER's `t`)."""

# Spline arrays whose length a re-fit may change (knots and values come in pairs).
_VARIABLE_LENGTH = {"yaw_v": "yaw_rmax", "tire.c_fz": "tire.c_val"}


# --- the name table ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PerName:
    """One exported name and how it is made from `ControllerParams` fields.

    `sources`: dotted `tvsjax.params` names (with `[i]` for one element, or `period`).
    `layout`:
    - "same": the one source as it is (scalar or vector);
    - "stack": scalar sources stacked into a row vector;
    - "repeat": the one scalar source written `n` times (read back: all must be equal);
    - "pm": `[-x, x]` of the one scalar source (read back: must be symmetric);
    - "const": `value`, no source (written for completeness, not read back).
    `gain`: a plain assignment (`P = 30;`), not a `Simulink.Parameter`.
    """

    name: str
    sources: tuple[str, ...]
    unit: str
    description: str
    section: str
    layout: str = "same"
    n: int = 0
    value: tuple[float, ...] = ()
    gain: bool = False


def _e(name, sources, unit, description, section, **kw) -> PerName:
    if isinstance(sources, str):
        sources = (sources,)
    return PerName(name, tuple(sources), unit, description, section, **kw)


_CTRL, _CONST, _TUNE, _BRAKE = "Control", "Constants", "Tunable Parameters", "Braking"
_STEER, _TIRE, _ONLY = "Steering Model", "Tire Models", "tvsjax-only parameters"

PER_NAMES: tuple[PerName, ...] = (
    _e("P", "p_gain", "1/s", "Proportional gain for PI controller", _CTRL, gain=True),
    _e("I", "i_gain", "1/s^2", "Integral gain for PI controller", _CTRL, gain=True),
    _e("T", "t_gain", "1/s", "Control signal feedback (tracking) gain", _CTRL, gain=True),
    _e("mu_factor", "mu_factor_y", "unitless",
       "Ratio of forces seen at calspan vs. actual condition (scales the F_y estimate)", _CTRL),
    _e("t", PERIOD, "s", "Controller timing", _CONST),
    _e("RE", "r_eff", "m", "Effective tire radius", _CONST),
    _e("s", ("geometry.sf", "geometry.sr"), "m", "Half track width (front, rear)", _CONST,
       layout="stack"),
    _e("l", ("geometry.lf", "geometry.lr"), "m", "CoG to axle distance (front, rear)", _CONST,
       layout="stack"),
    _e("gr", "gear_ratio", "unitless", "Gearbox gear ratio motor:wheel (FL FR RL RR)", _CONST),
    _e("motor_limit_torque", "t_motor", "Nm", "min & max motor torque", _CONST, layout="pm"),
    _e("motor_limit_power", "p_motor", "W", "Max per motor power", _CONST, layout="repeat", n=4),
    _e("motor_efficiency", "eta_m", "unitless", "Power efficiency of motor", _CONST,
       layout="repeat", n=4),
    _e("gearbox_efficiency", (), "unitless",
       "Power efficiency of gearbox (PER22 value; not a tvsjax parameter, folded into T2F)",
       _CONST, layout="const", value=(0.97, 0.97, 0.97, 0.97)),
    _e("J_z", "j_z", "kg m^2", "Polar mass moment of inertia about z-axis (controller's model)",
       _CONST),
    _e("min_speed_regen", "omega_regen_min", "rad/s",
       "Minimum motor speed required for regen braking", _CONST),
    _e("T2F", "c_t2f", "1/m", "Motor torque to ground force (FL FR RL RR)", _CONST),
    _e("tau", "tau_motor", "s", "Motor response time constant (0 disables the limit)", _TUNE),
    _e("k_limit", "k_limit", "unitless", "Combined slip at peak combined tire forces", _TUNE),
    _e("Ku", "ku", "s^2/m", "Understeer gradient of the vehicle (0.24/g in PER22)", _TUNE),
    _e("V_target", "yaw_v", "m/s", "Speed knots of the friction-limited yaw-rate spline", _TUNE),
    _e("max_yaw_field", "yaw_rmax", "rad/s", "Friction-limited yaw rate at the V_target knots",
       _TUNE),
    _e("brakecoeff", "brake_coef", "Nm/MPa", "Coefficient for brake torques (FL FR RL RR)",
       _BRAKE),
    _e("steer_slope", "steering.slope", "in/deg", "Rack travel per steering-wheel degree", _STEER),
    _e("S1", "steering.coef[0]", "deg/mm^3", "Tire angle cubic in rack travel x, x^3 term",
       _STEER),
    _e("S2", "steering.coef[1]", "deg/mm^2", "Tire angle cubic, x^2 term (sign flips left)",
       _STEER),
    _e("S3", "steering.coef[2]", "deg/mm", "Tire angle cubic, x term", _STEER),
    _e("S4", "steering.coef[3]", "deg", "Tire angle cubic, constant (sign flips left)", _STEER),
    _e("A1", "tire.kx_coef[0]", "1/unit slip", "kx model kx = A1*Fz + A2, Fz term", _TIRE),
    _e("A2", "tire.kx_coef[1]", "N/unit slip", "kx model, constant", _TIRE),
    _e("B1", "tire.mux_coef[0]", "1/N^2", "mu_x model B1*Fz^2 + B2*Fz + B3, Fz^2 term", _TIRE),
    _e("B2", "tire.mux_coef[1]", "1/N", "mu_x model, Fz term", _TIRE),
    _e("B3", "tire.mux_coef[2]", "unitless", "mu_x model, constant", _TIRE),
    _e("C1", "tire.muy_coef[0]", "1/N^3", "mu_y model C1*Fz^3 + ... + C4, Fz^3 term", _TIRE),
    _e("C2", "tire.muy_coef[1]", "1/N^2", "mu_y model, Fz^2 term", _TIRE),
    _e("C3", "tire.muy_coef[2]", "1/N", "mu_y model, Fz term", _TIRE),
    _e("C4", "tire.muy_coef[3]", "unitless", "mu_y model, constant", _TIRE),
    _e("FZ_C", "tire.c_fz", "N", "C model: normal-load knots of the PCHIP spline C(Fz)", _TIRE),
    _e("C_param", "tire.c_val", "N/rad", "C model: cornering stiffness at the FZ_C knots", _TIRE),
    _e("a", "tire.r_coef[0]", "unitless", "Non dimensional model R(k) = a*e^(b*k) + c*e^(d*k)",
       _TIRE),
    _e("b", "tire.r_coef[1]", "unitless", "Non dimensional model, b", _TIRE),
    _e("c", "tire.r_coef[2]", "unitless", "Non dimensional model, c", _TIRE),
    _e("d", "tire.r_coef[3]", "unitless", "Non dimensional model, d", _TIRE),
    _e("mu_factor_x", "mu_factor_x", "unitless",
       "Scale of the F_xmax estimate (PER22 does not scale it: 1)", _ONLY),
    _e("tire_lambda_mux", "tire.lambda_mux", "unitless", "Friction scale on mu_x of the estimate",
       _ONLY),
    _e("tire_lambda_muy", "tire.lambda_muy", "unitless", "Friction scale on mu_y of the estimate",
       _ONLY),
    _e("battery_limit_power", "p_batt", "W", "Battery discharge power limit (d*P_batt)", _ONLY),
    _e("regen_limit_power", "p_regen", "W", "Regen power limit", _ONLY),
    _e("est_mass", "mass", "kg", "Mass in the controller's load estimate", _ONLY),
    _e("est_cog_height", "cog_height", "m", "CoG height in the load estimate", _ONLY),
    _e("est_ClA", "cla", "m^2", "Downforce coefficient times area in the load estimate", _ONLY),
    _e("est_rho_air", "rho_air", "kg/m^3", "Air density in the load estimate", _ONLY),
    _e("est_roll_split_front", "roll_split_front", "unitless",
       "Front share of the lateral load transfer in the load estimate", _ONLY),
)  # fmt: skip
"""Every exported name in file order; see the module docstring for the layouts."""

TVSJAX_ONLY = tuple(e.name for e in PER_NAMES if e.section == _ONLY)
"""Names chosen by tvsjax for values that PER's `startup.m` does not have."""

_BY_NAME = {e.name: e for e in PER_NAMES}


# --- building and reading controllers ---------------------------------------------------------


def _float64_controller() -> ControllerParams:
    with jax.enable_x64(True):
        return ControllerParams.per22()


def _set(cp: ControllerParams, name: str, value: Any, *, source: str) -> ControllerParams:
    """`params.set` in float64, with variable-length spline arrays allowed."""
    if isinstance(value, bool) or not _is_numeric(value):
        raise UserError(f"{source}: {name!r} must be a number or a list of numbers, got {value!r}")
    base = name.split("[")[0]
    with jax.enable_x64(True):
        old = _params.get(cp, base)
        if base in _VARIABLE_LENGTH.keys() | _VARIABLE_LENGTH.values() and "[" not in name:
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim == 1 and arr.shape != np.shape(old):
                if arr.size < 2 or not np.all(np.isfinite(arr)):
                    raise UserError(f"{source}: {name!r} needs >= 2 finite values, got {value!r}")
                return eqx.tree_at(
                    lambda t: _params.get(t, base), cp, jax.numpy.asarray(arr, dtype=np.float64)
                )
        try:
            return _params.set(cp, name, value)
        except UserError as exc:
            raise UserError(f"{source}: {exc}") from None


def _is_numeric(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    if isinstance(value, (list, tuple)):
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    return isinstance(value, (np.ndarray, np.generic, jax.Array))


def _check_splines(cp: ControllerParams, source: str) -> None:
    for knots, vals in _VARIABLE_LENGTH.items():
        k = np.asarray(_params.get(cp, knots))
        v = np.asarray(_params.get(cp, vals))
        if k.shape != v.shape:
            raise UserError(
                f"{source}: {knots} and {vals} must have the same length, got {k.size} and {v.size}"
            )
        if np.any(np.diff(k) <= 0):
            raise UserError(f"{source}: {knots} must be strictly increasing, got {k.tolist()}")


def controller_from_result(
    result: Mapping[str, Any], key: str = "controller", *, source: str = "result.json"
) -> ControllerParams:
    """`ControllerParams` (float64 leaves) from the `key` table of a tuning result.

    The table maps every `tvsjax.params.leaf_names(ControllerParams.per22())` name to a number
    or list; set one by one on `ControllerParams.per22()`. An optional `period` [s] sets the
    static controller period. Missing or unknown names raise `UserError` naming them.
    """
    table = result.get(key)
    if not isinstance(table, Mapping):
        raise UserError(f"{source}: {key!r} must be an object of parameter values")
    cp = _float64_controller()
    names = _params.leaf_names(cp)
    unknown = sorted(set(table) - set(names) - {PERIOD})
    missing = [n for n in names if n not in table]
    if unknown:
        raise UserError(f"{source}: {key} has unknown parameter(s) {unknown}; known: {names}")
    if missing:
        raise UserError(f"{source}: {key} is missing parameter(s) {missing}")
    for n in names:
        cp = _set(cp, n, table[n], source=f"{source}: {key}")
    if PERIOD in table:
        cp = _with_period(cp, table[PERIOD], source=f"{source}: {key}")
    _check_splines(cp, f"{source}: {key}")
    return cp


def _with_period(cp: ControllerParams, value: Any, *, source: str) -> ControllerParams:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{source}: period must be a number [s], got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"{source}: period must be a positive number of seconds, got {value!r}")
    return dataclasses.replace(cp, period=float(value))


def controller_table(cp: ControllerParams) -> dict[str, float | list[float]]:
    """`{leaf name: float or list}` of `cp` in float64, plus `period`: the result.json form."""
    out: dict[str, float | list[float]] = {}
    for n in _params.leaf_names(cp):
        out[n] = _plain(_params.get(cp, n))
    out[PERIOD] = float(cp.period)
    return out


def _plain(x: Any) -> float | list[float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a) if a.ndim == 0 else [float(v) for v in a.reshape(-1)]


def _source_value(cp: ControllerParams, src: str) -> float | list[float]:
    if src == PERIOD:
        return float(cp.period)
    return _plain(_params.get(cp, src))


def per_values(cp: ControllerParams) -> dict[str, float | list[float]]:
    """`{PER name: float or list}` in `PER_NAMES` order, in `startup.m`'s shapes (float64)."""
    out: dict[str, float | list[float]] = {}
    for e in PER_NAMES:
        vals = [_source_value(cp, s) for s in e.sources]
        if e.layout == "same":
            out[e.name] = vals[0]
        elif e.layout == "stack":
            out[e.name] = [float(v) for v in vals]
        elif e.layout == "repeat":
            out[e.name] = [float(vals[0])] * e.n
        elif e.layout == "pm":
            out[e.name] = [-float(vals[0]), float(vals[0])]
        elif e.layout == "const":
            out[e.name] = list(e.value) if len(e.value) > 1 else e.value[0]
        else:  # pragma: no cover - table is static
            raise AssertionError(e.layout)
    return out


def controller_from_per(
    values: Mapping[str, Any], *, source: str = "exported parameters", ignore_unknown: bool = False
) -> ControllerParams:
    """Inverse of `per_values`: a `ControllerParams` (float64) from PER-named values.

    Every name of `PER_NAMES` except the "const" ones must be present; a "repeat" vector must
    hold equal values and `motor_limit_torque` must be `[-x x]`, since tvsjax has one value
    for them. Unknown names raise `UserError` unless `ignore_unknown`.
    """
    unknown = sorted(set(values) - set(_BY_NAME))
    if unknown and not ignore_unknown:
        raise UserError(f"{source}: unknown name(s) {unknown}")
    missing = [e.name for e in PER_NAMES if e.layout != "const" and e.name not in values]
    if missing:
        raise UserError(f"{source}: missing name(s) {missing}")
    cp = _float64_controller()
    for e in PER_NAMES:
        if e.layout == "const":
            continue
        v = values[e.name]
        where = f"{source}: {e.name}"
        if e.layout == "same":
            assign = [(e.sources[0], v)]
        else:
            vec = np.asarray(v, dtype=np.float64) if _is_numeric(v) else None
            size = {"stack": len(e.sources), "repeat": e.n, "pm": 2}[e.layout]
            if vec is None or vec.shape != (size,):
                raise UserError(f"{where}: expected a row vector of {size} numbers, got {v!r}")
            if e.layout == "stack":
                assign = list(zip(e.sources, (float(x) for x in vec), strict=True))
            elif e.layout == "repeat":
                if np.any(vec != vec[0]):
                    raise UserError(
                        f"{where}: tvsjax has one value for all motors; got different values "
                        f"{vec.tolist()}"
                    )
                assign = [(e.sources[0], float(vec[0]))]
            else:  # pm
                if vec[0] != -vec[1]:
                    raise UserError(f"{where}: expected [-x x] (symmetric), got {vec.tolist()}")
                assign = [(e.sources[0], float(vec[1]))]
        for src, val in assign:
            if src == PERIOD:
                cp = _with_period(cp, val, source=where)
            else:
                cp = _set(cp, src, val, source=source)
    _check_splines(cp, source)
    return cp


# --- run directories ---------------------------------------------------------------------------


def load_result(run_dir: str | os.PathLike) -> dict:
    """Read and check `RUN_DIR/result.json` of a finished tuning run.

    Raises `UserError` for a missing directory, an unfinished run (no `result.json`, or
    `finished` false), another file format or version, or a bad `controller` table.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise UserError(f"{run_dir}: no such run directory")
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a directory (expected a tvsjax tune run directory)")
    path = run_dir / "result.json"
    resume = (
        f"resume it with `tvsjax tune [JOB.toml] --out {run_dir} --resume` (the job it was "
        "started with), then export"
    )
    if not path.is_file():
        if any(run_dir.iterdir()):
            found = "checkpoint.json" if (run_dir / "checkpoint.json").exists() else "no result"
            raise UserError(f"{run_dir}: run not finished (no result.json; {found}); {resume}")
        raise UserError(f"{run_dir}: empty directory, not a tvsjax tune run (no result.json)")
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != RESULT_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise UserError(f"{path}: not a tvsjax tuning result (format {got!r}, expected "
                        f"{RESULT_FORMAT!r})")  # fmt: skip
    if doc.get("version") != RESULT_VERSION:
        raise UserError(
            f"{path}: result format version {doc.get('version')!r} is not supported by this "
            f"tvsjax (expected {RESULT_VERSION}); export it with the tvsjax that wrote it"
        )
    if doc.get("finished") is not True:
        raise UserError(f"{path}: run not finished; {resume}")
    for key in ("controller", "provenance", "objective", "verdict"):
        if not isinstance(doc.get(key), dict):
            raise UserError(f"{path}: missing or invalid {key!r} object")
    return doc


def provenance_from_result(result: Mapping[str, Any], run_dir: str | os.PathLike | None = None):
    """The provenance block every export carries: the run's provenance, objective and verdict,
    the source run directory and the export's own tvsjax version and date."""
    from tvsjax._version import __version__

    prov = dict(result.get("provenance", {}))
    out = {
        "package_version": prov.get("package_version"),
        "git_commit": prov.get("git_commit"),
        "config_hash": prov.get("config_hash"),
        "date": prov.get("date"),
        "objective": dict(result.get("objective", {})),
        "verdict": dict(result.get("verdict", {})),
    }
    if run_dir is not None:
        out["run_dir"] = str(Path(run_dir).resolve())
    out["exported_by"] = f"tvsjax {__version__}"
    out["export_date"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return out


def _provenance_lines(prov: Mapping[str, Any]) -> list[str]:
    """Human-readable provenance, one `label: value` per line (MATLAB and C comments)."""
    obj = prov.get("objective") or {}
    ver = prov.get("verdict") or {}
    passed = ver.get("passed")
    verdict = "PASSED" if passed is True else "FAILED" if passed is False else "unknown"
    rows = [
        ("package version", prov.get("package_version")),
        ("git commit", prov.get("git_commit") or "unknown (not a git checkout)"),
        ("config hash", prov.get("config_hash")),
        ("tuning date", prov.get("date")),
        ("objective, training", obj.get("train")),
        ("objective, held-out", obj.get("heldout")),
        ("held-out, exact allocator, baseline", obj.get("baseline_heldout_exact")),
        ("held-out, exact allocator, tuned", obj.get("tuned_heldout_exact")),
        ("validation verdict", f"{verdict}: {ver.get('message', '')}".rstrip(": ")),
        ("source run", prov.get("run_dir")),
        ("exported by", prov.get("exported_by")),
        ("export date", prov.get("export_date")),
    ]
    width = max(len(k) for k, _ in rows)
    lines = []
    for k, v in rows:
        if v is None:
            continue
        text = " ".join(str(v).split())  # one line, whatever the message held
        lines.append(f"{k + ':':<{width + 1}} {text}")
    return lines


# --- number formatting -------------------------------------------------------------------------


def _num(x: float, *, c: bool = False) -> str:
    """Shortest text that parses back to exactly `x` (float64). MATLAB: integers without
    ".0"; C: always a double literal."""
    x = float(x)
    if not math.isfinite(x):
        raise UserError(f"cannot export a non-finite value ({x})")
    if not c and x.is_integer() and abs(x) < 2**53:
        return "-0" if math.copysign(1.0, x) < 0 and x == 0 else str(int(x))
    return repr(x)


def _size(value: float | list[float]) -> str:
    return "1x1" if not isinstance(value, list) else f"1x{len(value)}"


def _baseline_note(e: PerName, value, baseline: Mapping | None, fmt) -> str:
    if baseline is None or e.name not in baseline or baseline[e.name] == value:
        return ""
    return f" (tuned; baseline {fmt(baseline[e.name])})"


# --- MATLAB ------------------------------------------------------------------------------------


def _matlab_value(v: float | list[float]) -> str:
    if isinstance(v, list):
        return "[" + " ".join(_num(x) for x in v) + "]"
    return _num(v)


def to_matlab(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> str:
    """A MATLAB parameter script in the style of PER's `startup.m` (TVS_SPEC 9).

    Gains as plain assignments, every other value as `name = Simulink.Parameter(value);`, each
    with `% description [size][unit]`; row vectors `[1 2 3]`; provenance in the header. With
    `baseline`, values that differ from it say so in their comment.
    """
    vals = per_values(cp)
    base = None if baseline is None else per_values(baseline)
    out = ["%% PER22 torque vectoring controller parameters, exported by tvsjax"]
    out.append("% Generated by `tvsjax export`; each line replaces the line of the same name in")
    out.append("% PER's startup.m (TVS_SPEC 9). Values in the controller's own units.")
    out.append("%")
    out += ["% " + line for line in _provenance_lines(provenance)]
    section = None
    for e in PER_NAMES:
        if e.section != section:
            section = e.section
            out.append("")
            out.append(f"%% {section}")
            if section == _ONLY:
                out.append("% Not in PER's startup.m: names chosen by tvsjax (est_ = the")
                out.append("% controller's load estimate, kept apart from the plant's values).")
        v = vals[e.name]
        rhs = _matlab_value(v)
        note = _baseline_note(e, v, base, _matlab_value)
        comment = f"% {e.description} [{_size(v)}][{e.unit}]{note}"
        if e.gain:
            out.append(f"{e.name} = {rhs}; {comment}")
        else:
            out.append(f"{e.name} = Simulink.Parameter({rhs}); {comment}")
    return "\n".join(out) + "\n"


_M_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_M_LINE = re.compile(
    r"^(?P<name>[A-Za-z][A-Za-z0-9_]*)\s*=\s*(?:Simulink\.Parameter\(\s*(?P<wrapped>[^()]*?)\s*\)"
    r"|(?P<plain>[^();]*?))\s*;\s*$"
)


def _parse_matlab_value(text: str, where: str) -> float | list[float]:
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        items = [t for t in re.split(r"[\s,]+", text[1:-1].strip()) if t]
        if not all(re.fullmatch(_M_NUM, t) for t in items):
            raise UserError(f"{where}: not a row vector of numbers: {text!r}")
        return [float(t) for t in items]
    if re.fullmatch(_M_NUM, text):
        return float(text)
    raise UserError(f"{where}: not a number or row vector: {text!r}")


def read_matlab(text: str) -> dict[str, float | list[float]]:
    """Values of a MATLAB parameter script as written by `to_matlab`: `{name: float or list}`.

    A reader for that subset, not MATLAB: lines `name = value;` and
    `name = Simulink.Parameter(value);` where value is a decimal number or a row vector
    `[1 2 3]` (spaces or commas); `%` starts a comment; blank and comment lines are skipped.
    Any other statement, or a name assigned twice, raises `UserError` with the line number.
    """
    out: dict[str, float | list[float]] = {}
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.split("%", 1)[0].strip()
        if not line:
            continue
        m = _M_LINE.match(line)
        if not m:
            raise UserError(f"line {i}: not a `name = value;` assignment: {raw.strip()!r}")
        name = m["name"]
        if name in out:
            raise UserError(f"line {i}: {name!r} assigned twice")
        value = m["wrapped"] if m["wrapped"] is not None else m["plain"]
        out[name] = _parse_matlab_value(value, f"line {i} ({name})")
    return out


# --- C header ----------------------------------------------------------------------------------


def _c_comment(text: str) -> str:
    return text.replace("*/", "* /")


def to_c_header(
    cp: ControllerParams,
    provenance: Mapping[str, Any],
    *,
    baseline: ControllerParams | None = None,
    guard: str = "TVS_PARAMS_H",
) -> str:
    """A C header: `static const double TVS_<name>` scalars and arrays under PER's names, each
    with `/* description [size][unit] */`, an include guard and a provenance comment."""
    vals = per_values(cp)
    base = None if baseline is None else per_values(baseline)

    def cval(v):
        if isinstance(v, list):
            return "{" + ", ".join(_num(x, c=True) for x in v) + "}"
        return _num(v, c=True)

    out = ["/* PER22 torque vectoring controller parameters, exported by tvsjax."]
    out.append(" * Generated by `tvsjax export --format c`; names are PER's startup.m names")
    out.append(f" * (TVS_SPEC 9) with the prefix {C_PREFIX}. Values in the controller's own units.")
    out.append(" *")
    out += [" * " + _c_comment(line) for line in _provenance_lines(provenance)]
    out.append(" */")
    out.append(f"#ifndef {guard}")
    out.append(f"#define {guard}")
    section = None
    for e in PER_NAMES:
        if e.section != section:
            section = e.section
            out.append("")
            note = ": names chosen by tvsjax, not in startup.m" if section == _ONLY else ""
            out.append(f"/* {section}{note} */")
        v = vals[e.name]
        dim = f"[{len(v)}]" if isinstance(v, list) else ""
        bn = _baseline_note(e, v, base, cval)
        comment = _c_comment(f"{e.description} [{_size(v)}][{e.unit}]{bn}")
        out.append(f"static const double {C_PREFIX}{e.name}{dim} = {cval(v)}; /* {comment} */")
    out.append("")
    out.append(f"#endif /* {guard} */")
    return "\n".join(out) + "\n"


_C_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_C_LINE = re.compile(
    r"static\s+const\s+double\s+(?P<name>[A-Za-z_][A-Za-z0-9_]*)\s*(?:\[(?P<n>\d*)\])?\s*=\s*"
    r"(?:\{(?P<arr>[^{}]*)\}|(?P<scalar>" + _C_NUM + r"))\s*;"
)


def read_c_header(text: str, prefix: str = C_PREFIX) -> dict[str, float | list[float]]:
    """Values of the `static const double` definitions of a header written by `to_c_header`:
    `{name without prefix: float or list}`. A reader for that subset, not a C parser: comments
    and preprocessor lines are skipped; a declared length must match the initializer."""
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    out: dict[str, float | list[float]] = {}
    for m in _C_LINE.finditer(text):
        name = m["name"]
        if prefix and name.startswith(prefix):
            name = name[len(prefix) :]
        if name in out:
            raise UserError(f"C header: {name!r} defined twice")
        if m["arr"] is not None:
            items = [t.strip() for t in m["arr"].split(",") if t.strip()]
            if not all(re.fullmatch(_C_NUM, t) for t in items):
                raise UserError(f"C header: {name}: not an array of numbers: {m['arr']!r}")
            if m["n"] and int(m["n"]) != len(items):
                raise UserError(f"C header: {name}[{m['n']}] has {len(items)} values")
            out[name] = [float(t) for t in items]
        else:
            out[name] = float(m["scalar"])
    return out


# --- JSON and TOML -----------------------------------------------------------------------------


def export_document(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> dict[str, Any]:
    """The structured export (JSON/TOML): format, version, provenance, and the same values
    twice: `parameters` under PER's names (startup.m shapes) and `controller` under tvsjax's
    dotted `ControllerParams` names (the result.json form, plus `period`). `meta` gives per PER
    name its size, unit, description and tvsjax field(s); `baseline_controller` (if given) the
    values tuning started from."""
    vals = per_values(cp)
    doc: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "provenance": dict(provenance),
        "parameters": vals,
        "controller": controller_table(cp),
        "meta": {
            e.name: {
                "size": _size(vals[e.name]),
                "unit": e.unit,
                "description": e.description,
                "tvsjax": list(e.sources),
                "tvsjax_only": e.section == _ONLY,
            }
            for e in PER_NAMES
        },
    }
    if baseline is not None:
        doc["baseline_controller"] = controller_table(baseline)
    return doc


def to_json(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> str:
    """`export_document` as indented JSON (floats written with repr: exact)."""
    doc = export_document(cp, provenance, baseline=baseline)
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_drop_none(v) for v in obj]
    return obj


def to_toml(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> str:
    """`export_document` as TOML (tomli_w). TOML has no null: provenance entries that are
    None (e.g. `git_commit` outside a git checkout) are left out."""
    import tomli_w

    doc = _drop_none(export_document(cp, provenance, baseline=baseline))
    head = (
        "# PER22 torque vectoring controller parameters, exported by tvsjax (`tvsjax export`).\n"
        "# [parameters]: PER's startup.m names; [controller]: tvsjax ControllerParams names.\n"
    )
    return head + tomli_w.dumps(doc)


def controller_from_export(doc: Mapping[str, Any], *, source: str = "export") -> ControllerParams:
    """`ControllerParams` from a parsed JSON/TOML export; `parameters` and `controller` must
    agree (a hand edit of only one of them is ambiguous and raises `UserError`)."""
    if doc.get("format") != EXPORT_FORMAT or doc.get("version") != EXPORT_VERSION:
        raise UserError(f"{source}: not a {EXPORT_FORMAT} version {EXPORT_VERSION} document")
    cp = controller_from_result(doc, "controller", source=source)
    cp_per = controller_from_per(doc.get("parameters") or {}, source=f"{source}: parameters")
    a, b = controller_table(cp), controller_table(cp_per)
    diff = [k for k in a if a[k] != b[k]]
    if diff:
        raise UserError(f"{source}: 'parameters' and 'controller' disagree on {diff}")
    return cp


# --- writing -----------------------------------------------------------------------------------

_WRITERS = {"matlab": to_matlab, "c": to_c_header, "json": to_json, "toml": to_toml}


def render(
    fmt: str,
    cp: ControllerParams,
    provenance: Mapping[str, Any],
    *,
    baseline: ControllerParams | None = None,
) -> str:
    """Text of one format (`FORMATS`)."""
    if fmt not in _WRITERS:
        raise UserError(f"unknown export format {fmt!r}; choose one of {list(FORMATS)} or 'all'")
    return _WRITERS[fmt](cp, provenance, baseline=baseline)


def export_run(
    run_dir: str | os.PathLike,
    formats: str | Sequence[str] = "all",
    out: str | os.PathLike | None = None,
    *,
    require_passed: bool = False,
) -> list[Path]:
    """Export a finished tuning run; returns the files written.

    `require_passed`: refuse (`UserError`) a run whose validation verdict did not pass; by
    default such a run is exported and its files say FAILED in their provenance.

    `formats`: one of `FORMATS`, "all", or a list. `out`: for one format a file name (or an
    existing directory to write the default name into); for several, a directory. Default:
    `RUN_DIR/export/` with `DEFAULT_FILENAMES`. Everything is checked and rendered before
    anything is written; each file is written atomically.
    """
    if isinstance(formats, str):
        fmts = list(FORMATS) if formats == "all" else [formats]
    else:
        fmts = list(dict.fromkeys(formats))
    for f in fmts:
        if f not in _WRITERS:
            raise UserError(f"unknown export format {f!r}; choose one of {list(FORMATS)} or 'all'")
    if not fmts:
        raise UserError("no export format given")
    result = load_result(run_dir)
    if require_passed and result["verdict"].get("passed") is not True:
        raise UserError(
            f"{run_dir}: validation verdict did not pass ({result['verdict'].get('message', '')})"
            "; not exported (drop --strict to export it anyway)"
        )
    cp = controller_from_result(result, "controller")
    baseline = None
    if isinstance(result.get("baseline_controller"), Mapping):
        baseline = controller_from_result(result, "baseline_controller")
    prov = provenance_from_result(result, run_dir)
    texts = {f: render(f, cp, prov, baseline=baseline) for f in fmts}

    run_dir = Path(run_dir)
    if out is None:
        paths = {f: run_dir / "export" / DEFAULT_FILENAMES[f] for f in fmts}
    else:
        out = Path(out)
        if len(fmts) == 1 and not out.is_dir():
            paths = {fmts[0]: out}
        else:
            if out.exists() and not out.is_dir():
                raise UserError(f"--out {out}: exists and is not a directory (several formats)")
            paths = {f: out / DEFAULT_FILENAMES[f] for f in fmts}
    for p in paths.values():
        if p.exists() and p.is_dir():
            raise UserError(f"{p}: is a directory")
        if p.parent.exists() and not p.parent.is_dir():
            raise UserError(f"{p.parent}: not a directory")
    for f, p in paths.items():
        write_text(p, texts[f])
    return list(paths.values())
