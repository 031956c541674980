"""The exported values: PER's `startup.m` names and how each is made from `ControllerParams`.

`PER_NAMES` is the table (one `PerName` per exported name, in file order); `per_values` turns a
controller into `{PER name: value}` in startup.m's shapes and `controller_from_per` back;
`controller_from_result` / `controller_table` read and write the dotted-name form of a tuning
run's `result.json`. Every controller here is built in float64 (`float64_controller`), so a
value stored in float64 is exported unchanged even when JAX runs in float32 (TVS_SPEC 9).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import numpy as np

from tvsjax import params as _params
from tvsjax._errors import UserError
from tvsjax.controller import ControllerParams

PERIOD = "period"
"""Name of the static controller period in `ControllerParams` (PER's `t`)."""

SETTINGS = ("allocation_mode", "power_row", "power_speed", "yaw_form")
"""The static string settings of `ControllerParams` that an export carries beside the values
(PER's startup.m has no names for them: PER's controller is `allocation_mode = "lp"`,
`power_row = "per22"`, `power_speed = "measured"`, `yaw_form = "table"`)."""

VARIABLE_LENGTH = {"yaw_v": "yaw_rmax", "tire.c_fz": "tire.c_val"}
"""Spline arrays whose length a re-fit may change (knots: values; they come in pairs)."""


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
_STEER, _TIRE = "Steering Model", "Tire Models"
SECTION_TVSJAX_ONLY = _ONLY = "tvsjax-only parameters"
"""Section of the names that PER's startup.m does not have."""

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
    _e("gr", "gear", "unitless", "Gearbox gear ratio motor:wheel (FL FR RL RR)", _CONST),
    _e("motor_limit_torque", "t_max", "Nm", "min & max motor torque", _CONST, layout="pm"),
    _e("motor_limit_power", "p_max", "W", "Max per motor power", _CONST, layout="repeat", n=4),
    _e("motor_efficiency", "eta_m", "unitless", "Power efficiency of motor", _CONST,
       layout="repeat", n=4),
    _e("gearbox_efficiency", (), "unitless",
       "Power efficiency of gearbox (PER22 value; not a tvsjax parameter, folded into T2F)",
       _CONST, layout="const", value=(0.97, 0.97, 0.97, 0.97)),
    _e("J_z", "izz", "kg m^2", "Polar mass moment of inertia about z-axis (controller's model)",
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
    _e("est_cog_height", "h_cg", "m", "CoG height in the load estimate", _ONLY),
    _e("est_ClA", "cla", "m^2", "Downforce coefficient times area in the load estimate", _ONLY),
    _e("est_rho_air", "rho_air", "kg/m^3", "Air density in the load estimate", _ONLY),
    _e("est_roll_split_front", "roll_split_front", "unitless",
       "Front share of the lateral load transfer in the load estimate", _ONLY),
    _e("yaw_mu_V", "yaw_mu_v", "m/s",
       "Speed knots of mu(V) in the friction-limited yaw limit r_max = c*mu(V)*g/V", _ONLY),
    _e("yaw_mu", "yaw_mu", "unitless", "mu(V) at the yaw_mu_V knots (friction-limited form)",
       _ONLY),
    _e("yaw_c", "yaw_c", "unitless", "c of the friction-limited yaw limit c*mu(V)*g/V", _ONLY),
    _e("yaw_sharpness", "yaw_sharpness", "unitless",
       "Smooth yaw saturation sharpness (0: the hard clip the controller runs with)", _ONLY),
)  # fmt: skip
"""Every exported name in file order; see the module docstring for the layouts."""

TVSJAX_ONLY = tuple(e.name for e in PER_NAMES if e.section == _ONLY)
"""Names chosen by tvsjax for values that PER's `startup.m` does not have."""

BY_NAME = {e.name: e for e in PER_NAMES}


# --- building and reading controllers ---------------------------------------------------------


def float64_controller() -> ControllerParams:
    with jax.enable_x64(True):
        return ControllerParams.per22()


def set_value(cp: ControllerParams, name: str, value: Any, *, source: str) -> ControllerParams:
    """`params.set` in float64, with variable-length spline arrays allowed."""
    if isinstance(value, bool) or not is_numeric(value):
        raise UserError(f"{source}: {name!r} must be a number or a list of numbers, got {value!r}")
    base = name.split("[")[0]
    with jax.enable_x64(True):
        old = _params.get(cp, base)
        if base in VARIABLE_LENGTH.keys() | VARIABLE_LENGTH.values() and "[" not in name:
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


def is_numeric(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    if isinstance(value, (list, tuple)):
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    return isinstance(value, (np.ndarray, np.generic, jax.Array))


def check_splines(cp: ControllerParams, source: str) -> None:
    for knots, vals in VARIABLE_LENGTH.items():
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
    static controller period; an optional `controller_static` object of `result` (a tuning
    result's) sets the `SETTINGS` (`with_settings`; tuning never changes them, so the tuned
    and the baseline controller share it). Missing or unknown names raise `UserError` naming
    them.
    """
    table = result.get(key)
    if not isinstance(table, Mapping):
        raise UserError(f"{source}: {key!r} must be an object of parameter values")
    cp = float64_controller()
    names = _params.leaf_names(cp)
    unknown = sorted(set(table) - set(names) - {PERIOD})
    missing = [n for n in names if n not in table]
    if unknown:
        raise UserError(f"{source}: {key} has unknown parameter(s) {unknown}; known: {names}")
    if missing:
        raise UserError(f"{source}: {key} is missing parameter(s) {missing}")
    for n in names:
        cp = set_value(cp, n, table[n], source=f"{source}: {key}")
    if PERIOD in table:
        cp = with_period(cp, table[PERIOD], source=f"{source}: {key}")
    static = result.get("controller_static")
    if static is not None:
        if not isinstance(static, Mapping):
            raise UserError(f"{source}: 'controller_static' must be an object of settings")
        cp = with_settings(cp, static, source=f"{source}: controller_static")
    check_splines(cp, f"{source}: {key}")
    return cp


def with_period(cp: ControllerParams, value: Any, *, source: str) -> ControllerParams:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{source}: period must be a number [s], got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"{source}: period must be a positive number of seconds, got {value!r}")
    return dataclasses.replace(cp, period=float(value))


def controller_table(cp: ControllerParams) -> dict[str, float | list[float]]:
    """`{leaf name: float or list}` of `cp` in float64, plus `period`: the result.json form."""
    out: dict[str, float | list[float]] = {}
    for n in _params.leaf_names(cp):
        out[n] = plain(_params.get(cp, n))
    out[PERIOD] = float(cp.period)
    return out


def controller_settings(cp: ControllerParams) -> dict[str, str]:
    """`{setting: value}` of the static string settings `SETTINGS` of `cp`."""
    return {k: getattr(cp, k) for k in SETTINGS}


def with_settings(cp: ControllerParams, settings: Mapping[str, Any], *,
                  source: str) -> ControllerParams:
    """`cp` with the static settings of `settings` (`SETTINGS` keys; other keys such as
    `period` are ignored here). A bad value raises `UserError` naming it and the choices."""
    from tvsjax.allocator import POWER_ROWS
    from tvsjax.controller import ALLOCATION_MODES, POWER_SPEEDS, YAW_FORMS

    choices = {"allocation_mode": ALLOCATION_MODES, "power_row": POWER_ROWS,
               "power_speed": POWER_SPEEDS, "yaw_form": YAW_FORMS}
    kw = {}
    for k in SETTINGS:
        if k in settings:
            v = settings[k]
            if v not in choices[k]:
                raise UserError(f"{source}: {k} = {v!r}: choose one of {', '.join(choices[k])}")
            kw[k] = v
    return dataclasses.replace(cp, **kw) if kw else cp


def settings_line(cp: ControllerParams) -> str:
    """One comment line naming the static settings (MATLAB and C exports)."""
    return "controller settings (static, no startup.m names): " + ", ".join(
        f"{k} = {v}" for k, v in controller_settings(cp).items())


def plain(x: Any) -> float | list[float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a) if a.ndim == 0 else [float(v) for v in a.reshape(-1)]


def source_value(cp: ControllerParams, src: str) -> float | list[float]:
    if src == PERIOD:
        return float(cp.period)
    return plain(_params.get(cp, src))


def per_values(cp: ControllerParams) -> dict[str, float | list[float]]:
    """`{PER name: float or list}` in `PER_NAMES` order, in `startup.m`'s shapes (float64)."""
    out: dict[str, float | list[float]] = {}
    for e in PER_NAMES:
        vals = [source_value(cp, s) for s in e.sources]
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
    values: Mapping[str, Any],
    *,
    source: str = "exported parameters",
    ignore_unknown: bool = False,
    partial: bool = False,
) -> ControllerParams:
    """Inverse of `per_values`: a `ControllerParams` (float64) from PER-named values.

    Every name of `PER_NAMES` except the "const" ones must be present (with `partial`, a
    missing name keeps PER22's value: a team's startup.m lacks the `TVSJAX_ONLY` names; see
    `missing_names`); a "repeat" vector must hold equal values and `motor_limit_torque` must be
    `[-x x]`, since tvsjax has one value for them. Unknown names raise `UserError` unless
    `ignore_unknown`.
    """
    unknown = sorted(set(values) - set(BY_NAME))
    if unknown and not ignore_unknown:
        raise UserError(f"{source}: unknown name(s) {unknown}")
    missing = missing_names(values)
    if missing and not partial:
        raise UserError(f"{source}: missing name(s) {missing}")
    cp = float64_controller()
    for e in PER_NAMES:
        if e.layout == "const" or e.name not in values:
            continue
        v = values[e.name]
        where = f"{source}: {e.name}"
        if e.layout == "same":
            assign = [(e.sources[0], v)]
        else:
            vec = np.asarray(v, dtype=np.float64) if is_numeric(v) else None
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
                cp = with_period(cp, val, source=where)
            else:
                cp = set_value(cp, src, val, source=source)
    check_splines(cp, source)
    return cp


def missing_names(values: Mapping[str, Any]) -> list[str]:
    """The names of `PER_NAMES` (except the "const" ones) that `values` lacks."""
    return [e.name for e in PER_NAMES if e.layout != "const" and e.name not in values]
