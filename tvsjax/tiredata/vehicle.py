"""Tire samples from vehicle runs, and the controller's tire fit alone against them (issue 5).

Moved here from `tvsjax.tune` (issue 9): it belongs with the tire data. `tvsjax.tune` keeps
the names as re-exports.
"""

from __future__ import annotations

import numpy as np


def vehicle_tire_data(res, *, min_speed: float = 2.0):
    """Tire samples (`tvsjax.tiredata.ttc.TireData`) from simulated (or logged) vehicle runs.

    Every wheel at every controller step of every run in `res` (a `simulate_batch` result)
    becomes one sample: normal load, slip angle, slip ratio and the tire forces, in the
    project's conventions (TVS_SPEC 0), on the road the car drove on. Steps slower than
    `min_speed` [m/s] (standstill-regularised slips) are dropped."""
    from tvsjax.tiredata import ttc

    tr = res.trace
    speed = np.hypot(np.asarray(tr.vx), np.asarray(tr.vy))
    keep = np.broadcast_to((speed > min_speed)[..., None], np.shape(tr.fz)).ravel()
    col = {
        k: np.asarray(getattr(tr, k), dtype=np.float64).ravel()[keep]
        for k in ("fz", "fx", "fy", "alpha", "slip")
    }
    n = col["fz"].size
    z = np.zeros(n)
    t = np.broadcast_to(np.asarray(tr.t, np.float64)[..., None], np.shape(tr.fz)).ravel()[keep]
    info = ttc.RunInfo(
        file="<simulated vehicle runs>",
        tireid="plant",
        testid="closed loop",
        title="",
        run_type="unknown",
        units="SI",
        n_rows=n,
        n_dropped=int(keep.size - n),
        slip_channel="SL",
        fz_sign=1.0,
        alpha_sign=1.0,
        slip_sign=1.0,
    )
    return ttc.TireData(
        **col,
        camber=z,
        time=t,
        speed=np.repeat(speed.ravel(), 4)[keep],
        omega=z,
        pressure=z,
        mx=z,
        mz=z,
        loaded_radius=z,
        effective_radius=z,
        temp_surface=z,
        run=np.zeros(n, dtype=int),
        runs=(info,),
    )


def fit_controller_tire(data, start=None, *, steps: int = 1000, progress: bool = False):
    """Fit the controller's tire model ALONE to vehicle data (issue 5, item 2).

    `data`: a `TireData` (from `vehicle_tire_data` on simulated runs, or from logged
    vehicle data with the same columns); `start`: the starting `TireParams` (default PER22's
    Calspan fit). Runs the global gradient fit of `tvsjax.tiredata.fit` (optax, positive
    transforms). The data are on the road the car drove on, so the fitted tire already carries
    the road friction: use it with `mu_factor_y = mu_factor_x = 1`. Returns the fit result
    (`tirefit.GradientFit`: `.params`, `.loss` per step)."""
    from tvsjax.tire import TireParams
    from tvsjax.tiredata import fit as tirefit

    start = TireParams.per22() if start is None else start
    return tirefit.fit_gradient(data, start, steps=steps, progress=progress)
