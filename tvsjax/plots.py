"""Figures of simulated runs: moved to `tvsjax.app.figures` (built on `matplotlib.figure.Figure`,
no backend switch); the names used before are re-exported here so existing callers keep working.
"""

from tvsjax.app.figures import (
    WHEELS,
    all_figures,
    gg,
    path,
    power,
    slips,
    speed,
    torques,
    understeer,
    utilisation,
    yaw_rate,
)

__all__ = [
    "WHEELS",
    "all_figures",
    "gg",
    "path",
    "power",
    "slips",
    "speed",
    "torques",
    "understeer",
    "utilisation",
    "yaw_rate",
]
