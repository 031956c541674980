"""What each status flag means, in words, for every output a person reads (reports, tables).

`STATUS_LEGEND` covers every `tvsjax.simulate.Status` flag of a run and `ALLOC_LEGEND` every
`tvsjax.allocator.AllocStatus` flag of one controller step (the `alloc_status` column of the
time series). `flag_names` turns a code into its names, "OK" for none.
"""

from __future__ import annotations

from tvsjax.allocator import AllocStatus
from tvsjax.simulate import Status

_RUN = {
    "OK": "no flag raised: the run did what the manoeuvre asked",
    "FALLBACK": "some controller steps inside the manoeuvre were not allocated optimally (yaw "
    "target or power relaxed, or torque bounds in conflict); see fallback_fraction",
    "INFEASIBLE": "some allocation steps failed even after relaxation (torques not trusted)",
    "SPUN_OUT": "|sideslip| > 0.5 rad or |yaw rate| > 4 rad/s at some time",
    "NUMERICAL": "a non-finite state appeared; the run was frozen at its last finite state",
    "INVALID_INPUT": "a parameter of the scenario is non-finite or impossible "
    "(tvsjax.validity); its KPIs are NaN",
    "OFF_PATH": "the path-following driver left its reference path by more than "
    "tvsjax.kpis.OFF_PATH_TOL (see path_error)",
    "SPEED_NOT_HELD": "the car did not hold the driver's target speed over the steady window "
    "(see speed_error); speed-dependent KPIs were taken at another speed",
}

_ALLOC = {
    "OPTIMAL": "every level of the allocation met",
    "YAW_RELAXED": "yaw target unreachable; the nearest reachable yaw acceleration was used",
    "POWER_RELAXED": "power interval unreachable inside the bounds; nearest power used",
    "BOUNDS_CONFLICT": "lb > ub for some motor; that torque set to clip(0, ub, lb)",
    "FAILED": "residual above tolerance; torques within bounds but not trusted",
    "INVALID_INPUT": "non-finite input; torques zero",
}

STATUS_LEGEND: dict[str, str] = {
    "OK": _RUN["OK"],
    **{f.name: _RUN.get(f.name, f"flag {f.name} of tvsjax.simulate.Status") for f in Status},
}
"""{flag name: meaning} for every `tvsjax.simulate.Status` member, "OK" (no flag) first
(iterating an `IntFlag` skips its zero member, so OK is named explicitly)."""

ALLOC_LEGEND: dict[str, str] = {
    "OPTIMAL": _ALLOC["OPTIMAL"],
    **{
        f.name: _ALLOC.get(f.name, f"flag {f.name} of tvsjax.allocator.AllocStatus")
        for f in AllocStatus
    },
}
"""{flag name: meaning} for every `tvsjax.allocator.AllocStatus` member."""


def flag_names(code: int) -> list[str]:
    """Names of the `Status` flags set in `code` (["OK"] when none)."""
    names = [f.name for f in Status if f.value and (int(code) & f.value)]
    return names or ["OK"]
