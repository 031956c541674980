"""Per-scenario input validity, computed under jit (the library's side of issue 12).

`invalid_code(scenario)` returns an int32 bit set for ONE scenario (vmap for a batch), 0 when
every parameter is finite and inside its physically possible range. `simulate.simulate` calls
it once per scenario and, when it is not 0, sets `Status.INVALID_INPUT` and replaces that
scenario's KPIs by NaN (the run itself still happens: under vmap nothing can be skipped, and
the other scenarios of the batch are untouched). Bits:

- `NONFINITE_GAIN` (1): a controller gain (`p_gain`, `i_gain`, `t_gain`) or the yaw-rate
  reference (`yaw_rmax`, `ku`) is NaN or ±inf: the controller would act on NaN (issue 12: a NaN
  gain used to give only FALLBACK, with finite KPIs);
- `NONFINITE` (2): some float leaf of the plant, controller, driver or manoeuvre (gains
  included) is NaN or ±inf;
- `OUT_OF_RANGE` (4): a finite value outside its range in `RANGES`.

`RANGES` holds what is physically possible with a wide margin, not what is plausible for a
Formula Student car (that tighter check, which catches e.g. grams given for kilograms, is the
configuration layer's): each entry is (lo, hi, closed), NaN bounds meaning unbounded, `closed`
whether the bounds themselves are allowed. Per-wheel leaves are checked element by element.
`violations(scenario)` lists the failing names and values of one concrete scenario (eager, for
messages); `explain(code)` names the bits.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import Array

from tvsjax import params as _params
from tvsjax._numerics import all_finite

NONFINITE_GAIN = 1
NONFINITE = 2
OUT_OF_RANGE = 4

_INF = math.inf

RANGES: dict[str, tuple[float, float, bool]] = {
    # plant (dynamics.PlantParams; units there)
    "plant.mass": (0.0, _INF, False),
    "plant.h_cg": (0.0, _INF, True),
    "plant.izz": (0.0, _INF, False),
    "plant.cda": (0.0, _INF, True),
    "plant.rho_air": (0.0, _INF, True),
    "plant.g": (0.0, _INF, False),
    "plant.roll_split_front": (0.0, 1.0, True),
    "plant.c_rr": (0.0, _INF, True),
    "plant.omega_rr": (0.0, _INF, False),
    "plant.r_eff": (0.0, _INF, False),
    "plant.eta_gb": (0.0, 1.0, False),  # (0, 1]: 1 allowed, see _UPPER_CLOSED
    "plant.eta_m": (0.0, 1.0, False),
    "plant.t_max": (0.0, _INF, True),
    "plant.p_max": (0.0, _INF, True),
    "plant.tau_motor": (0.0, _INF, True),
    "plant.brake_omega_off": (0.0, _INF, True),
    "plant.brake_fade_width": (0.0, _INF, False),
    "plant.v_reg": (0.0, _INF, False),
    "plant.spin_floor": (0.0, _INF, True),
    "plant.j_wheel": (0.0, _INF, False),
    "plant.gear": (0.0, _INF, False),
    "plant.brake_coef": (0.0, _INF, True),
    "plant.mu_road": (0.0, _INF, False),
    "plant.geometry.lf": (0.0, _INF, False),
    "plant.geometry.lr": (0.0, _INF, False),
    "plant.geometry.sf": (0.0, _INF, False),
    "plant.geometry.sr": (0.0, _INF, False),
    "plant.tire.lambda_mux": (0.0, _INF, False),
    "plant.tire.lambda_muy": (0.0, _INF, False),
    # controller (controller.ControllerParams)
    "controller.p_gain": (0.0, _INF, True),
    "controller.i_gain": (0.0, _INF, True),
    "controller.t_gain": (0.0, _INF, True),
    "controller.yaw_rmax": (0.0, _INF, True),
    "controller.ku": (0.0, _INF, True),
    "controller.izz": (0.0, _INF, False),
    "controller.r_eff": (0.0, _INF, False),
    "controller.gear": (0.0, _INF, False),
    "controller.c_t2f": (0.0, _INF, False),
    "controller.eta_m": (0.0, 1.0, False),
    "controller.p_max": (0.0, _INF, True),
    "controller.t_max": (0.0, _INF, True),
    "controller.p_batt": (0.0, _INF, True),
    "controller.p_regen": (0.0, _INF, True),
    "controller.tau_motor": (0.0, _INF, True),
    "controller.k_limit": (0.0, _INF, False),
    "controller.mu_factor_x": (0.0, _INF, False),
    "controller.mu_factor_y": (0.0, _INF, False),
    "controller.mass": (0.0, _INF, False),
    "controller.h_cg": (0.0, _INF, True),
    "controller.roll_split_front": (0.0, 1.0, True),
    "controller.tire.lambda_mux": (0.0, _INF, False),
    "controller.tire.lambda_muy": (0.0, _INF, False),
    # driver (driver.DriverParams)
    "driver.kp": (0.0, _INF, True),
    "driver.ki": (0.0, _INF, True),
    "driver.gain_speed": (0.0, _INF, False),
    "driver.gain_floor": (0.0, 1.0, True),
    "driver.brake_pressure_max": (0.0, _INF, True),
    "driver.wheelbase": (0.0, _INF, False),
    # manoeuvre (manoeuvres.make validates these eagerly; here they are checked again because
    # a batch can be edited with tree_at)
    "manoeuvre.duration": (0.0, _INF, False),
    "manoeuvre.v0": (0.0, _INF, True),
    "manoeuvre.mu_road": (0.0, _INF, False),
}
"""Physically possible range per parameter name (module docstring)."""

_UPPER_CLOSED = {"plant.eta_gb", "plant.eta_m", "controller.eta_m"}
"""Efficiencies: 0 excluded, 1 (lossless) allowed."""

GAINS = ("controller.p_gain", "controller.i_gain", "controller.t_gain", "controller.yaw_rmax",
         "controller.ku")
"""Leaves whose non-finite values get `NONFINITE_GAIN`."""

_GROUPS = ("plant", "controller", "driver", "manoeuvre")


def _in_range(name: str, x: Array) -> Array:
    lo, hi, closed = RANGES[name]
    ok = (x >= lo) if closed else (x > lo)
    if name in _UPPER_CLOSED:
        ok &= x <= hi
    elif hi != _INF:
        ok &= (x <= hi) if closed else (x < hi)
    return jnp.all(ok)


def invalid_code(scenario) -> Array:
    """Bit set (int32, shape ()) of what is wrong with ONE scenario; 0 = valid (module
    docstring). Pure, traceable: use under jit and vmap."""
    gains_finite = all_finite([_params.get(scenario, n) for n in GAINS])
    finite = all_finite([getattr(scenario, g) for g in _GROUPS])  # every float leaf
    in_range = jnp.all(jnp.stack([_in_range(n, _params.get(scenario, n)) for n in RANGES]))
    # a NaN is not "in range" either; report it as non-finite only
    code = jnp.where(gains_finite, 0, NONFINITE_GAIN)
    code = code | jnp.where(finite, 0, NONFINITE)
    code = code | jnp.where(in_range | ~finite, 0, OUT_OF_RANGE)
    return jnp.asarray(code, dtype=jnp.int32)


def explain(code: int) -> list[str]:
    """Names of the bits set in `code`."""
    names = {NONFINITE_GAIN: "NONFINITE_GAIN", NONFINITE: "NONFINITE",
             OUT_OF_RANGE: "OUT_OF_RANGE"}
    return [v for k, v in names.items() if int(code) & k]


def violations(scenario) -> list[str]:
    """Human-readable list of the invalid parameters of ONE concrete scenario (eager), e.g.
    "plant.mass = -300.0: outside (0, inf)"; empty when `invalid_code` would be 0."""
    out = []
    for g in _GROUPS:
        for name in _params.leaf_names(getattr(scenario, g), g + "."):
            v = np.asarray(_params.get(scenario, name))
            if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v)):
                out.append(f"{name} = {v.tolist()}: not finite")
    for name, (lo, hi, closed) in RANGES.items():
        v = np.asarray(_params.get(scenario, name))
        if np.all(np.isfinite(v)) and not bool(_in_range(name, jnp.asarray(v))):
            left = "[" if closed else "("
            right = "]" if (closed or name in _UPPER_CLOSED) and hi != _INF else ")"
            out.append(f"{name} = {v.tolist()}: outside {left}{lo:g}, {hi:g}{right}")
    return out
