"""Key performance indicators of one simulated run, computed inside jit from its trace.

All reductions are masked to the manoeuvre's window, so runs of different lengths and kinds
share one batch; every KPI is finite (a KPI that does not apply to a manoeuvre, like the time
to 75 m of a skidpad run, takes a documented fallback value and its `*_reached` flag is 0).
Most KPIs are differentiable almost everywhere (the tuner trains on them); the threshold
crossings are interpolated linearly between samples so that their times move smoothly.

Definitions (`Trace` fields in SI units; windows in seconds of simulation time t):

- `yaw_rms` [rad/s]: RMS of r − r_ref over t_event <= t <= duration.
- `ay_peak` [m/s²]: max |a_y| over the run; `ay_steady` [m/s²]: mean a_y over the last
  `STEADY_WINDOW` s of the manoeuvre.
- `beta_peak` [rad]: max |β|, β = atan2(V_y, V_x) body sideslip.
- `understeer_gradient` [deg/g]: slope K of δ_avg − L·r/V against a_y/g (the single-track
  relation δ = L/R + K·a_y) by least squares over samples after t_event with speed > 2 m/s and
  |a_y| <= `LINEAR_AY` (linear range); meaningful for ramp steer at constant speed.
- `yaw_gain` [1/s]: steady r / steering-wheel angle over the steady window.
- `responsiveness` [1/s]: slope of r against the road-wheel angle δ_avg over the first
  `RESPONSE_WINDOW` = 0.2 s after t_event (seed 001, section 5.8 and Table 6).
- `time_to_75m` [s]: time at which the distance travelled reaches 75 m (duration if never,
  `reached_75m` = 0).
- `braking_distance` [m]: distance from t_event until the speed first drops below
  `STOP_SPEED` (distance to the end of the run if it never does, `stopped` = 0).
- `torque_chatter` [N·m/s]: total variation of the four motor torques per second,
  Σ_i Σ_k |T_i[k] − T_i[k−1]| / duration.
- `energy` [J]: battery energy drawn over the manoeuvre (regeneration counts negative).
- `fallback_fraction` [-]: fraction of controller steps whose allocation was not optimal.
- `exit_speed` [m/s]: speed at the end of the manoeuvre; `max_lateral_offset` [m]:
  max |y| (path deviation proxy for straight-line tests).
- `windup_fraction` [-]: fraction of controller steps of the manoeuvre with the anti-windup
  clamp active (w = 0, TVS_SPEC 6): "tracks r_ref but cannot hold it" shows here (0 when the
  trace carries no `wound_up`).
- `torque_step_mean` [N·m]: mean |T_i[k] − T_i[k−1]| per motor and controller step (the
  chatter metric of issue 10; ≤ 0.25 N·m is its target on the 6 m/s noisy slalom).
- `path_error` [m], `speed_error` [m/s]: how far the run left its reference path and its
  target speed; `path_time` [s]: the time at which the distance travelled reaches the length
  of the reference path ahead of the start (the lap time of `track`, the skidpad's laps;
  the duration if never) (`tracking`, which needs the manoeuvre; the others come from
  `compute`).

`KPI_APPLIES` / `applies` say which KPIs mean something for which manoeuvre kind; outputs
for people report the others as null.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from tvsjax._numerics import safe_norm

STEADY_WINDOW = 2.0
LINEAR_AY = 4.0
RESPONSE_WINDOW = 0.2
STOP_SPEED = 0.5
G = 9.81

KPI_NAMES = (
    "yaw_rms",
    "ay_peak",
    "ay_steady",
    "beta_peak",
    "understeer_gradient",
    "yaw_gain",
    "responsiveness",
    "time_to_75m",
    "reached_75m",
    "braking_distance",
    "stopped",
    "torque_chatter",
    "energy",
    "fallback_fraction",
    "exit_speed",
    "max_lateral_offset",
    "windup_fraction",
    "torque_step_mean",
    "path_error",
    "speed_error",
    "path_time",
)

KPI_UNITS = {
    "yaw_rms": "rad/s",
    "ay_peak": "m/s^2",
    "ay_steady": "m/s^2",
    "beta_peak": "rad",
    "understeer_gradient": "deg/g",
    "yaw_gain": "1/s",
    "responsiveness": "1/s",
    "time_to_75m": "s",
    "reached_75m": "-",
    "braking_distance": "m",
    "stopped": "-",
    "torque_chatter": "N*m/s",
    "energy": "J",
    "fallback_fraction": "-",
    "exit_speed": "m/s",
    "max_lateral_offset": "m",
    "windup_fraction": "-",
    "torque_step_mean": "N*m",
    "path_error": "m",
    "speed_error": "m/s",
    "path_time": "s",
}


TRACE_UNITS = {
    "t": "s",
    "x": "m",
    "y": "m",
    "psi": "rad",
    "vx": "m/s",
    "vy": "m/s",
    "r": "rad/s",
    "ax": "m/s^2",
    "ay": "m/s^2",
    "distance": "m",
    "steer_wheel": "rad",
    "delta": "rad",
    "r_ref": "rad/s",
    "r_des": "rad/s",
    "torque": "N*m",
    "lb": "N*m",
    "ub": "N*m",
    "fz": "N",
    "fx": "N",
    "fy": "N",
    "alpha": "rad",
    "slip": "-",
    "utilisation": "-",
    "power": "W",
    "energy": "J",
    "pedal": "-",
    "brake_pressure": "MPa",
    "target_speed": "m/s",
    "alloc_status": "-",
}
"""Unit of each `Trace` field in the CSV files (per-wheel columns share their field's unit)."""


class Trace(eqx.Module):
    """Time series of one run at the controller rate, each of shape (n,) or (n, 4).

    Ground pose `x`, `y` [m], `psi` [rad]; body `vx`, `vy` [m/s], `r` [rad/s], `ax`, `ay`
    [m/s²]; `distance` [m] travelled; `steer_wheel` [rad]; `delta` [rad] mean front road-wheel
    angle; `r_ref`, `r_des` [rad/s]; per wheel `torque`, `lb`, `ub` [N·m], `fz`, `fx`, `fy`
    [N], `alpha` [rad], `slip` [-], `utilisation` [-] (|F|/(μF_z) of the plant tire);
    `power` [W] battery power, `energy` [J] cumulative; driver `pedal` [-], `brake_pressure`
    [MPa], `target_speed` [m/s]; `alloc_status` (int) per step.
    """

    t: Array
    x: Array
    y: Array
    psi: Array
    vx: Array
    vy: Array
    r: Array
    ax: Array
    ay: Array
    distance: Array
    steer_wheel: Array
    delta: Array
    r_ref: Array
    r_des: Array
    torque: Array
    lb: Array
    ub: Array
    fz: Array
    fx: Array
    fy: Array
    alpha: Array
    slip: Array
    utilisation: Array
    power: Array
    energy: Array
    pedal: Array
    brake_pressure: Array
    target_speed: Array
    alloc_status: Array
    wound_up: Array | None = None


def _mean(x, w):
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def _slope(x, y, w):
    """Weighted least-squares slope of y on x (0 if x has no spread in the window)."""
    n = jnp.maximum(jnp.sum(w), 1.0)
    mx = jnp.sum(w * x) / n
    my = jnp.sum(w * y) / n
    sxx = jnp.sum(w * jnp.square(x - mx))
    sxy = jnp.sum(w * (x - mx) * (y - my))
    ok = sxx > 1e-12
    return jnp.where(ok, sxy / jnp.where(ok, sxx, 1.0), 0.0)


def _first_crossing(t, value, level, active):
    """Interpolated first time at which `value` rises through `level` while `active`;
    returns (time, found). `value` is assumed sampled at times `t`."""
    above = (value >= level) & active
    found = jnp.any(above)
    k = jnp.argmax(above)  # first index at/above the level
    km1 = jnp.maximum(k - 1, 0)
    v0, v1 = value[km1], value[k]
    dv = v1 - v0
    frac = jnp.where(jnp.abs(dv) > 1e-9, (level - v0) / jnp.where(jnp.abs(dv) > 1e-9, dv, 1.0), 1.0)
    frac = jnp.clip(jnp.where(k > 0, frac, 1.0), 0.0, 1.0)
    return t[km1] + frac * (t[k] - t[km1]), found


def compute(tr: Trace, duration: Array, t_event: Array, wheelbase: Array) -> dict[str, Array]:
    """All KPIs of one run (scalars), keyed by `KPI_NAMES`."""
    t = tr.t
    in_run = (t <= duration + 1e-9).astype(t.dtype)
    after = in_run * (t >= t_event).astype(t.dtype)
    steady = in_run * (t >= duration - STEADY_WINDOW).astype(t.dtype)
    speed = safe_norm(tr.vx, tr.vy)

    err = tr.r - tr.r_ref
    yaw_rms = jnp.sqrt(_mean(jnp.square(err), after) + 1e-12)
    ay_peak = jnp.max(jnp.abs(tr.ay) * in_run)
    ay_steady = _mean(tr.ay, steady)
    beta = jnp.arctan2(tr.vy, jnp.maximum(jnp.abs(tr.vx), 0.5))
    beta_peak = jnp.max(jnp.abs(beta) * in_run)

    moving = (speed > 2.0).astype(t.dtype)
    linear = after * moving * (jnp.abs(tr.ay) <= LINEAR_AY).astype(t.dtype)
    kin = tr.delta - wheelbase * tr.r / jnp.maximum(speed, 2.0)
    understeer = _slope(tr.ay / G, jnp.rad2deg(kin), linear)

    sw = _mean(tr.steer_wheel, steady)
    yaw_gain = jnp.where(
        jnp.abs(sw) > 1e-4, _mean(tr.r, steady) / jnp.where(jnp.abs(sw) > 1e-4, sw, 1.0), 0.0
    )
    resp_w = after * (t <= t_event + RESPONSE_WINDOW + 1e-9).astype(t.dtype)
    responsiveness = _slope(tr.delta, tr.r, resp_w)

    t75, reached = _first_crossing(t, tr.distance, 75.0, in_run > 0)
    time_to_75m = jnp.where(reached, t75, duration)

    slow = -speed
    t_stop, stopped = _first_crossing(t, slow, -STOP_SPEED, after > 0)
    d_event = jnp.interp(t_event, t, tr.distance)
    d_end = jnp.interp(jnp.minimum(duration, t[-1]), t, tr.distance)
    d_stop = jnp.where(stopped, jnp.interp(t_stop, t, tr.distance), d_end)
    braking_distance = d_stop - d_event

    dtq = jnp.abs(jnp.diff(tr.torque, axis=0)) * in_run[1:, None]
    torque_chatter = jnp.sum(dtq) / duration
    energy = jnp.interp(jnp.minimum(duration, t[-1]), t, tr.energy)
    nonopt = (tr.alloc_status != 0).astype(t.dtype)
    fallback_fraction = _mean(nonopt, in_run)
    exit_speed = jnp.interp(jnp.minimum(duration, t[-1]), t, speed)
    max_lateral_offset = jnp.max(jnp.abs(tr.y) * in_run)
    if tr.wound_up is None:
        windup_fraction = jnp.zeros((), t.dtype)
    else:
        windup_fraction = _mean(tr.wound_up, in_run)
    torque_step_mean = jnp.sum(dtq) / jnp.maximum(4.0 * jnp.sum(in_run[1:]), 1.0)
    return dict(
        yaw_rms=yaw_rms,
        ay_peak=ay_peak,
        ay_steady=ay_steady,
        beta_peak=beta_peak,
        understeer_gradient=understeer,
        yaw_gain=yaw_gain,
        responsiveness=responsiveness,
        time_to_75m=time_to_75m,
        reached_75m=reached.astype(t.dtype),
        braking_distance=braking_distance,
        stopped=stopped.astype(t.dtype),
        torque_chatter=torque_chatter,
        energy=energy,
        fallback_fraction=fallback_fraction,
        exit_speed=exit_speed,
        max_lateral_offset=max_lateral_offset,
        windup_fraction=windup_fraction,
        torque_step_mean=torque_step_mean,
    )


# --- tracking of the manoeuvre's path and speed (status flags OFF_PATH, SPEED_NOT_HELD) --------

OFF_PATH_TOL = 1.5
"""Largest distance [m] from the reference path that still counts as on it: half the width of
a Formula Student skidpad lane (3 m). Beyond it the run's status gets `OFF_PATH`."""
SPEED_TOL = 1.0
"""Absolute speed tolerance [m/s] of `SPEED_NOT_HELD`."""
SPEED_TOL_REL = 0.1
"""Relative speed tolerance of `SPEED_NOT_HELD` (of the target speed); the larger one counts."""

TRACKING_NAMES = ("path_error", "speed_error", "path_time")
"""The KPIs of `KPI_NAMES` that `tracking` computes (`compute` the others)."""


def _segment_distance(px, py, ax, ay, bx, by):
    """Distance [m] from the point (px, py) to each segment a-b (arrays of segments)."""
    dx, dy = bx - ax, by - ay
    len2 = dx * dx + dy * dy
    ok = len2 > 1e-12
    u = jnp.where(ok, ((px - ax) * dx + (py - ay) * dy) / jnp.where(ok, len2, 1.0), 0.0)
    u = jnp.clip(u, 0.0, 1.0)
    return safe_norm(px - (ax + u * dx), py - (ay + u * dy))


def path_distance(x: Array, y: Array, path_x: Array, path_y: Array) -> Array:
    """Distance [m] of each point (x[k], y[k]) (ground frame) to the polyline (path_x, path_y):
    the minimum over its segments of the point-to-segment distance. Shapes (n,), (m,) -> (n,).
    Evaluated in blocks of time samples (`lax.map`), so the memory is O(block·m), not O(n·m)."""
    import jax

    ax, ay, bx, by = path_x[:-1], path_y[:-1], path_x[1:], path_y[1:]

    def one(p):
        return jnp.min(_segment_distance(p[0], p[1], ax, ay, bx, by))

    return jax.lax.map(one, jnp.stack([x, y], axis=-1), batch_size=64)


def tracking(tr: Trace, man, duration: Array) -> dict[str, Array]:
    """How well the run followed the manoeuvre's reference (ONE run, inside jit).

    - `path_error` [m]: max distance of the CoG from the reference path over the manoeuvre
      until the path's end is reached (`path_time`; beyond it the driver has nothing to
      follow), for path-following manoeuvres (`man.path_w` = 1: skidpad, lane change, split-μ,
      track); 0 for the others.
    - `speed_error` [m/s]: mean |V − V_target| over the last `STEADY_WINDOW` s of the
      manoeuvre at the samples where the driver tracks a speed (pedal not overridden,
      `pedal_w` < 0.5); 0 where it never does (acceleration, braking).
    - `speed_tolerance` [m/s]: max(`SPEED_TOL`, `SPEED_TOL_REL`·mean target speed) there.
    - `path_time` [s]: first time the distance travelled reaches the path's length ahead of
      its vertex nearest the start point (0, 0) (interpolated; `duration` if never; for
      manoeuvres without a path the straight default path, 405 m, is rarely reached).

    `man` is the run's `tvsjax.manoeuvres.Manoeuvre`; `duration` the manoeuvre's length [s].
    """
    from tvsjax import manoeuvres as _man

    t = tr.t
    in_run = t <= duration + 1e-9
    start = jnp.argmin(jnp.hypot(man.path_x, man.path_y))
    ahead = man.path_s[-1] - man.path_s[start]
    t_path, reached = _first_crossing(t, tr.distance, ahead, in_run)
    path_time = jnp.where(reached, t_path, duration)
    dist = path_distance(tr.x, tr.y, man.path_x, man.path_y)
    on_path = in_run & (t <= path_time)
    path_error = jnp.where(man.path_w > 0.5, jnp.max(jnp.where(on_path, dist, 0.0)), 0.0)
    _, pw = _man.pedal_at(man, t)  # elementwise in t
    steady = in_run & (t >= duration - STEADY_WINDOW) & (pw < 0.5)
    w = steady.astype(t.dtype)
    speed = safe_norm(tr.vx, tr.vy)
    speed_error = _mean(jnp.abs(speed - tr.target_speed), w)
    tol = jnp.maximum(SPEED_TOL, SPEED_TOL_REL * _mean(tr.target_speed, w))
    return dict(path_error=path_error, speed_error=speed_error, speed_tolerance=tol,
                path_time=path_time)


KPI_APPLIES: dict[str, tuple[str, ...] | None] = {
    "ay_steady": ("constant_velocity_turn", "step_steer", "ramp_steer",
                  "constant_steer_increasing_speed", "skidpad", "constant_radius"),
    "yaw_gain": ("constant_velocity_turn", "step_steer", "ramp_steer",
                 "constant_steer_increasing_speed"),
    "understeer_gradient": ("ramp_steer", "constant_steer_increasing_speed",
                            "constant_velocity_turn", "constant_radius"),
    "responsiveness": ("constant_velocity_turn", "step_steer", "ramp_steer", "sine_steer",
                       "sine_with_dwell", "impulse_steer", "sine_step", "fishhook"),
    "time_to_75m": ("acceleration",),
    "reached_75m": ("acceleration",),
    "braking_distance": ("braking", "split_mu_braking", "split_mu_braking_no_steerback"),
    "path_time": ("skidpad", "double_lane_change", "track"),
    "stopped": ("braking", "split_mu_braking", "split_mu_braking_no_steerback"),
    "max_lateral_offset": ("acceleration", "braking", "split_mu_braking",
                           "split_mu_braking_no_steerback"),
    "path_error": ("skidpad", "double_lane_change", "split_mu_braking", "constant_radius",
                   "track"),
    "speed_error": ("constant_velocity_turn", "step_steer", "ramp_steer",
                    "constant_steer_increasing_speed", "sine_steer", "sine_with_dwell",
                    "impulse_steer", "double_lane_change", "skidpad", "sine_step", "fishhook",
                    "track"),
}  # fmt: skip
"""Manoeuvre kinds each KPI means something for (a KPI not listed applies to every kind). The
others still get a finite value inside jit (the tuner needs one); reports show them as null.
`ay_steady`/`yaw_gain` need a held steering input, `understeer_gradient` a slow sweep through
the linear range, `responsiveness` a steering-wheel input (not the path-following driver),
`max_lateral_offset` a straight line (a skidpad's |y| is its diameter), `path_error` the
path-following driver, `speed_error` a driver that tracks a target speed."""


def applies(name: str, kind: str, values: dict | None = None) -> bool:
    """Whether KPI `name` means something for a run of manoeuvre `kind` (`KPI_APPLIES`); with
    the run's KPI `values` ({name: number}) also the data rules: `time_to_75m` only when 75 m
    were reached, `braking_distance` only when the car stopped."""
    kinds = KPI_APPLIES.get(name)
    if kinds is not None and kind not in kinds:
        return False
    if values is not None:
        if name == "time_to_75m" and values.get("reached_75m") == 0:
            return False
        if name == "braking_distance" and values.get("stopped") == 0:
            return False
    return True
