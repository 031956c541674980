"""Allowed ranges of the job parameters whose fields do not declare them yet (see
`tvsjax.schema`: a declared leaf is checked against its own field, never against these tables),
the ranges of manoeuvre builder arguments, and the limits of a job (delay, duration, runs)."""

from __future__ import annotations

from tvsjax.config.values import Rule

MAX_DELAY = 0.5
"""Largest accepted sensor-to-motor delay [s]."""
STEER_MAX_DEG = 180.0
"""Largest steering-wheel angle a manoeuvre may ask for [deg]: beyond any FS car's lock (PER22's
rack fit, TVS_SPEC 2, covers about ±120°); a larger value is a typing or unit mistake."""
MIN_DURATION = 0.1
"""Shortest accepted manoeuvre [s] (about 7 controller periods of 15 ms)."""
MAX_DURATION = 3600.0
"""Largest accepted simulated time [s]."""
MAX_RUNS = 100_000
"""Largest accepted number of runs after product expansion."""

POS = Rule(0.0)
NONNEG = Rule(0.0, lo_closed=True)
FRACTION = Rule(0.0, 1.0, lo_closed=True)

SHARED_RULES = {
    "geometry.lf": POS,
    "geometry.lr": POS,
    "geometry.sf": POS,
    "geometry.sr": POS,
    "tire.lambda_mux": POS,
    "tire.lambda_muy": POS,
    "tire.c_fz": Rule(0.0, lo_closed=True, increasing=True),
    "tire.c_val": NONNEG,
}
"""Rules for the sub-models that the car and the controller both carry."""

CONTROLLER_RULES = dict(SHARED_RULES)
"""Ranges of the controller's sub-model leaves (`geometry.*`, `tire.*`); its own leaves declare
theirs on their fields (`tvsjax.controller.ControllerParams`)."""

BUILDER_ARG_RULES = {
    "speed": Rule(0.0, 40.0, lo_closed=True),
    "v_start": Rule(0.0, 40.0, lo_closed=True),
    "duration": Rule(0.0, MAX_DURATION),
    "ramp_time": POS,
    "step_time": POS,
    "rise": POS,
    "freq": POS,
    "cycles": POS,
    "laps": POS,
    "radius": POS,
    "rate_deg_s": POS,
    "dwell": NONNEG,
    "mu_low": Rule(0.0, 2.0),
    "steer_deg": Rule(-STEER_MAX_DEG, STEER_MAX_DEG, lo_closed=True),
    "max_deg": Rule(0.0, STEER_MAX_DEG),
}
"""Ranges of manoeuvre builder arguments [m/s, s, Hz, m, deg/s, deg]; keys starting with `t_`
(event times [s]) must be >= 0 and before the manoeuvre's end."""


RENAMED = {
    "controller.cog_height": "controller.h_cg",
    "controller.gear_ratio": "controller.gear",
    "controller.t_motor": "controller.t_max",
    "controller.p_motor": "controller.p_max",
    "controller.j_z": "controller.izz",
}
"""Parameter names of earlier versions and their names now: the controller's beliefs are named
like the car's quantities (`PlantParams`), one name per physical quantity."""


def renamed_message(key: str, name: str) -> str | None:
    """The error message for an old parameter name (`RENAMED`, e.g. name
    "controller.cog_height" given at `key`), or None if `name` is not an old one."""
    base = name.split("[", 1)[0]
    new = RENAMED.get(base)
    if new is None:
        return None
    return (f"{key}: '{base}' is now '{new}' (the controller's belief is named like the car's "
            "quantity); rename the key")
