"""Friction estimation on recorded data: CSV logs, `tvsjax simulate` run directories, reports.

The library side of `tvsjax estimate-friction` (the CLI only parses and prints).

A log is a CSV file with a header line of channel names and one row per sample:

- `t` [s] time, strictly increasing;
- `ay` [m/s²] lateral acceleration at the CoG (body y, > 0 to the right);
- `r` [rad/s] yaw rate (> 0 right turn);
- `vx` [m/s] forward speed;
- `delta` [rad] mean front road-wheel angle (> 0 steers right), or `steer_wheel` [rad]
  steering-wheel angle, converted with the car's steering model (TVS_SPEC 2).

Optional: `mz_long` [m²/s²], the yaw moment of the longitudinal tire forces per unit mass, or
the motor torques `torque_fl`, `torque_fr`, `torque_rl`, `torque_rr` [N·m] from which it is
computed with the controller's model (`drive_yaw_moment`). A torque-vectoring car makes a yaw
moment the seed's eq 18 does not know about: without it C₀ comes out far too low (PER22 with TV
on a dry-road sine steer reads as packed snow). Other columns are ignored; this is the column
set of `timeseries/<name>.csv` in a `tvsjax simulate` run directory (written by
`tvsjax._cli_simulate.timeseries_csv`). Non-finite values are kept: the estimator skips those
samples and flags them `BAD_SAMPLE`.

Outputs of `write_report` (a staged `tvsjax.rundir.RunDir`: assembled in a temporary directory,
renamed into place at the end; `manifest.json` says what it is):
`estimate/<name>.csv` (t and every `friction.EstimatorOutput` field), `summary.json` (per log
its final class, C₀, validity, status counts), `figures/<name>.png`.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tvsjax._errors import UserError
from tvsjax.rundir import RunDir

REQUIRED = ("t", "ay", "r", "vx")
"""Channels every log needs; plus `delta` or `steer_wheel`."""
TORQUES = ("torque_fl", "torque_fr", "torque_rl", "torque_rr")
"""Motor torque channels [N·m] (FL, FR, RL, RR) of a `tvsjax simulate` time series."""


def load_log(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a CSV log; returns {channel: float array (n,)} for t, ay, r, vx, delta.

    Raises `UserError` for a missing file, a missing channel (naming it and the channels that
    are there), fewer than 2 rows, unparsable numbers or a time column that is not strictly
    increasing."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: log file not found") from None
    lines = text.splitlines()
    if not lines:
        raise UserError(f"{path}: empty file; expected a CSV header with {list(REQUIRED)} "
                        "and delta or steer_wheel")  # fmt: skip
    names = [c.strip() for c in lines[0].lstrip("#").split(",")]
    missing = [c for c in REQUIRED if c not in names]
    if "delta" not in names and "steer_wheel" not in names:
        missing.append("delta (or steer_wheel)")
    if missing:
        raise UserError(f"{path}: missing channel(s) {missing}; the log has {names}. Needed: "
                        "t [s], ay [m/s^2], r [rad/s], vx [m/s], delta [rad] (or "
                        "steer_wheel [rad])")  # fmt: skip
    try:
        data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2)
    except ValueError as exc:
        raise UserError(f"{path}: cannot parse the numbers ({exc})") from None
    if data.shape[0] < 2 or data.shape[1] != len(names):
        raise UserError(f"{path}: need at least 2 rows of {len(names)} values, got shape "
                        f"{data.shape}")  # fmt: skip
    cols = {n: data[:, i] for i, n in enumerate(names)}
    t = cols["t"]
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        k = int(np.argmax(~np.isfinite(t[1:]) | (np.diff(t) <= 0))) + 1
        raise UserError(f"{path}: channel t must be finite and strictly increasing; row {k + 1} "
                        f"has t = {t[k]} after {t[k - 1]}")  # fmt: skip
    out = {c: cols[c] for c in REQUIRED}
    for c in ("delta", "steer_wheel", "mz_long", *TORQUES):
        if c in cols:
            out[c] = cols[c]
    return out


def road_wheel_angle(log: dict[str, np.ndarray], steering) -> np.ndarray:
    """Mean front road-wheel angle [rad]: `delta` if logged, else from `steer_wheel` through
    `steering` (`SteeringParams`, TVS_SPEC 2), with the static toe removed."""
    if "delta" in log:
        return np.asarray(log["delta"], float)
    from tvsjax.steering import tire_angles

    tl, tr = tire_angles(steering, np.asarray(log["steer_wheel"], float))
    tl0, tr0 = tire_angles(steering, 0.0)
    return np.asarray(0.5 * (tl + tr) - 0.5 * (tl0 + tr0))


def drive_yaw_moment(log: dict[str, np.ndarray], controller) -> np.ndarray:
    """Yaw moment of the drive forces per unit mass [m²/s²]: `mz_long` if logged, else
    Σ x_i·C_T2F,i·T_i / m from the motor torques with the controller's moment arms, tire angles
    and mass (`controller.ControllerParams`, TVS_SPEC 7), else zeros (no torque vectoring)."""
    n = log["t"].size
    if "mz_long" in log:
        return np.asarray(log["mz_long"], float)
    if controller is None or not all(c in log for c in TORQUES):
        return np.zeros(n)
    from tvsjax.controller import moment_arms
    from tvsjax.steering import tire_angles

    if "steer_wheel" in log:
        tl, tr = tire_angles(controller.steering, np.asarray(log["steer_wheel"], float))
    else:
        tl = tr = np.asarray(log["delta"], float)
    import jax

    arm_x, _ = jax.vmap(moment_arms, in_axes=(None, 0, 0))(controller, tl, tr)  # (n, 4)
    torque = np.stack([np.asarray(log[c], float) for c in TORQUES], axis=1)
    c_t2f = np.asarray(controller.c_t2f)
    return np.sum(np.asarray(arm_x) * c_t2f * torque, axis=1) / float(controller.mass)


def find_logs(source: str | os.PathLike) -> list[tuple[str, Path]]:
    """(name, path) of the logs in `source`: a CSV file, or a `tvsjax simulate` run
    directory (its `timeseries/*.csv`, baseline runs as `baseline/<name>`)."""
    src = Path(source)
    if src.is_file():
        return [(src.stem, src)]
    if src.is_dir():
        ts = src / "timeseries"
        if not ts.is_dir():
            raise UserError(f"{src}: not a tvsjax simulate run directory (no timeseries/); pass "
                            "a CSV log or a run directory written with time series")  # fmt: skip
        logs = [(p.stem, p) for p in sorted(ts.glob("*.csv"))]
        logs += [(f"baseline/{p.stem}", p) for p in sorted((ts / "baseline").glob("*.csv"))]
        if not logs:
            raise UserError(f"{ts}: no CSV time series in the run directory")
        return logs
    raise UserError(f"{src}: no such file or directory")


def run_logs(logs: Sequence[tuple[str, Path]], params, steering, controller=None):
    """Estimate on each log; returns [(name, t, EstimatorOutput as NumPy, summary dict)].

    `steering` converts `steer_wheel` to road-wheel angles; `controller` (or None: no torque
    vectoring) turns logged motor torques into the drive yaw moment (`drive_yaw_moment`)."""
    import jax

    from tvsjax.estimation import friction as fr

    est = jax.jit(fr.estimate)
    results = []
    for name, path in logs:
        log = load_log(path)
        delta = road_wheel_angle(log, steering)
        mz = drive_yaw_moment(log, controller)
        _, out = est(params, log["t"], log["ay"], log["r"], log["vx"], delta, mz)
        out = jax.tree.map(np.asarray, out)
        s = fr.summarise(params, out)
        if s["first_valid_index"] is not None:
            s["first_valid_time_s"] = float(log["t"][s["first_valid_index"]])
        s["status_counts"] = {f.name: int(np.sum((out.status & int(f)) != 0))
                              for f in fr.Status if f.value}  # fmt: skip
        s["samples"] = int(log["t"].size)
        s["drive_yaw_moment"] = ("logged" if "mz_long" in log else "from motor torques"
                                 if np.any(mz != 0) else "none")  # fmt: skip
        s["source"] = str(path)
        results.append((name, log["t"], out, s))
    return results


def estimate_csv(t: np.ndarray, out) -> str:
    """CSV text of one run's estimate: t and every `EstimatorOutput` field."""
    import dataclasses

    names = ["t"] + [f.name for f in dataclasses.fields(out)]
    cols = [t] + [np.asarray(getattr(out, n), float) for n in names[1:]]
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack(cols), fmt="%.7g", delimiter=",", header=",".join(names),
               comments="")  # fmt: skip
    return buf.getvalue()


def figure(name: str, t: np.ndarray, out, params):
    """C₀ estimate, friction class and gate against time (`matplotlib.figure.Figure`)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 7), constrained_layout=True)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    ax1.plot(t, out.c0, label="C0 estimate")
    for c, n in zip(np.asarray(params.class_c0), params.class_names, strict=True):
        ax1.axhline(c, lw=0.7, ls="--", color="0.5")
        ax1.annotate(n, (t[0], c), fontsize=7, va="bottom")
    ax1.set(ylabel="C0 [1/rad]", yscale="log", title=f"{name}: friction estimate")
    ax2.step(t, out.class_index, where="post", label="class (−1: not enough excitation)")
    ax2.set(ylabel="class", yticks=range(-1, len(params.class_names)),
            yticklabels=["none", *params.class_names])  # fmt: skip
    ax3.plot(t, out.gate, label="update gate")
    ax3.plot(t, out.lam, label="forgetting factor")
    ax3.set(xlabel="t [s]", ylim=(-0.05, 1.05))
    ax3.legend(fontsize=8)
    return fig


def open_report(out: str | os.PathLike, source: str, *, force: bool = False) -> RunDir:
    """The staged run directory of a friction-estimate report at `out`, opened (and so checked)
    before anything is estimated (`tvsjax.rundir`: a non-empty `out` needs `force`)."""
    h = hashlib.sha256(str(source).encode()).hexdigest()
    return RunDir.staged(out, kind="estimate-friction", job_hash=h, force=force)


def write_report(rd: RunDir, results, params, meta: dict, *, figures: bool = True) -> Path:
    """Write the estimate CSVs, summary.json and figures of `run_logs` results into the staged
    run directory `rd` (from `open_report`) and move it into place (nothing partial is left:
    on an error the staged directory is removed)."""
    with rd:
        for name, t, o, _ in results:
            rd.write_text(Path("estimate") / f"{name}.csv", estimate_csv(t, o))
            if figures:
                rd.save_figure(Path("figures") / f"{name}.png", figure(name, t, o, params))
        rd.write_json("summary.json", {
            **meta,
            "classes": dict(zip(params.class_names, np.asarray(params.class_c0).tolist(),
                                strict=True)),
            "class_mu": dict(zip(params.class_names, np.asarray(params.class_mu).tolist(),
                                 strict=True)),
            "runs": {name: s for name, _, _, s in results},
        })  # fmt: skip
    return rd.target


