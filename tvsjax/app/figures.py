"""Figures of simulated runs, built on `matplotlib.figure.Figure` (no pyplot, no backend switch).

Every `*_figure` function returns a `Figure` and leaves the caller's matplotlib state alone (a
notebook's inline backend keeps working); `save` writes one as PNG atomically, `png_bytes`
renders it for embedding (the HTML report). The older file-writing functions (`path`,
`yaw_rate`, `torques`, `slips`, `utilisation`, `power`, `all_figures`) keep their names and
signatures and draw the same figures.

Inputs: one run's trace is any object with the `tvsjax.kpis.Trace` field names as attributes
(a `Trace` of NumPy or JAX arrays without batch axis, or `tvsjax.app.report.CsvTrace` read back
from a run directory's CSV), per-wheel fields of shape (n, 4) in the order FL, FR, RL, RR. A
list of runs is a sequence of `(label, trace)` or `(label, trace, tracks_reference)`; the
no-TV car (`tracks_reference` False, or a 2-tuple whose label starts with "no TV") does not
follow r_ref, so its r_ref and r_des are not drawn.

Units on every axis. Signs (TVS_SPEC 0, SAE): x forward, y to the right, yaw rate > 0 turning
right; the path is drawn with y downwards, as seen from above.
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from tvsjax._io import atomic_write

WHEELS = ("FL", "FR", "RL", "RR")
G = 9.81
"""Gravity [m/s²] for accelerations in g."""
DPI = 110

YAW_MIN_SPAN = 0.1
"""Smallest y-range [rad/s] of the yaw-rate axes, so a straight run's 1e-8 rad/s round-off is
drawn as the flat line it is, not autoscaled into noise."""


@dataclasses.dataclass(frozen=True)
class Series:
    """One run in a figure: its label, its trace and whether its controller tracks r_ref."""

    label: str
    trace: Any
    tracks_reference: bool = True


def _series(runs) -> list[Series]:
    out = []
    for r in runs:
        if isinstance(r, Series):
            out.append(r)
        elif len(r) == 3:
            out.append(Series(str(r[0]), r[1], bool(r[2])))
        else:
            label = str(r[0])
            out.append(Series(label, r[1], not label.lower().startswith("no tv")))
    return out


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def new_figure(figsize=(8, 4.5), nrows=1, ncols=1, **kw):
    """A `Figure` (constrained layout) and its axes (`Figure.subplots`)."""
    fig = Figure(figsize=figsize, layout="constrained")
    axes = fig.subplots(nrows, ncols, **kw)
    return fig, axes


def save(fig: Figure, path: str | os.PathLike, dpi: int = DPI) -> None:
    """Write `fig` as PNG to `path` atomically (`tvsjax._io.atomic_write`)."""
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)


def png_bytes(fig: Figure, dpi: int = DPI) -> bytes:
    """`fig` rendered as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _min_span(ax, values: Sequence[np.ndarray], span: float) -> None:
    """Widen the y-limits to at least `span` around the data (no autoscale into round-off)."""
    vals = [np.asarray(v)[np.isfinite(v)] for v in values]
    vals = [v for v in vals if v.size]
    if not vals:
        return
    lo = min(float(v.min()) for v in vals)
    hi = max(float(v.max()) for v in vals)
    if hi - lo < span:
        mid = 0.5 * (hi + lo)
        if abs(mid) < span:  # near zero: centre on 0 so "nothing happens" reads as 0
            mid = 0.0
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)


def _speed(tr) -> np.ndarray:
    return np.hypot(_np(tr.vx), _np(tr.vy))


# --- figures of one or several runs -------------------------------------------------------------


def path_figure(runs, reference: tuple[np.ndarray, np.ndarray] | None = None,
                reference_label: str = "reference path") -> Figure:  # fmt: skip
    """Ground-frame path [m] of each run, with the manoeuvre's reference path (the skidpad
    circle, the lane-change centre line) in grey when given: `reference` = (x, y) arrays."""
    fig, ax = new_figure((6.5, 5.5))
    if reference is not None:
        ax.plot(_np(reference[0]), _np(reference[1]), color="0.6", lw=3, alpha=0.6,
                label=reference_label)  # fmt: skip
    for s in _series(runs):
        ax.plot(_np(s.trace.x), _np(s.trace.y), label=s.label)
        ax.plot(_np(s.trace.x)[-1:], _np(s.trace.y)[-1:], "o", ms=4, color=ax.lines[-1].get_color())
    ax.set_xlabel("x [m] (forward at start)")
    ax.set_ylabel("y [m] (right of start)")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Path (seen from above; dot: end of run)")
    return fig


def yaw_rate_figure(runs) -> Figure:
    """Yaw rate r [rad/s] of each run; for controllers that track it, the reference r_ref
    (dashed) and the unlimited r_des = θV/(L + K_uV²) (dotted, TVS_SPEC 6). The y-range is at
    least `YAW_MIN_SPAN`."""
    fig, ax = new_figure((8, 4.5))
    shown = []
    refs = False
    for i, s in enumerate(_series(runs)):
        c = f"C{i % 10}"
        t = _np(s.trace.t)
        ax.plot(t, _np(s.trace.r), color=c, label=f"{s.label}: r")
        shown.append(_np(s.trace.r))
        if s.tracks_reference:
            refs = True
            ax.plot(t, _np(s.trace.r_ref), color=c, ls="--", lw=1, label=f"{s.label}: r_ref")
            ax.plot(t, _np(s.trace.r_des), color=c, ls=":", lw=1, label=f"{s.label}: r_des")
            shown.append(_np(s.trace.r_ref))
    _min_span(ax, shown, YAW_MIN_SPAN)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("yaw rate [rad/s] (> 0 right)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    note = " (r_des: before the friction limit r_max(V))" if refs else ""
    ax.set_title("Yaw rate" + (" vs reference" if refs else "") + note, fontsize=10)
    return fig


def speed_figure(runs) -> Figure:
    """Speed |V| [m/s] of each run against the driver's target speed (dashed)."""
    fig, ax = new_figure((8, 4))
    for i, s in enumerate(_series(runs)):
        c = f"C{i % 10}"
        t = _np(s.trace.t)
        ax.plot(t, _speed(s.trace), color=c, label=f"{s.label}: speed")
        ax.plot(t, _np(s.trace.target_speed), color=c, ls="--", lw=1,
                label=f"{s.label}: target")  # fmt: skip
    ax.set_xlabel("t [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Speed vs the driver's target")
    return fig


def gg_figure(runs) -> Figure:
    """g-g diagram: longitudinal a_x against lateral a_y [g] (body axes, a_y > 0 to the right,
    i.e. a right turn), with circles at 0.5, 1 and 1.5 g."""
    fig, ax = new_figure((5.5, 5.5))
    phi = np.linspace(0, 2 * np.pi, 181)
    for rad in (0.5, 1.0, 1.5):
        ax.plot(rad * np.sin(phi), rad * np.cos(phi), color="0.8", lw=0.8)
        ax.annotate(f"{rad:g} g", (rad * 0.71, rad * 0.71), fontsize=7, color="0.5")
    for s in _series(runs):
        ax.plot(_np(s.trace.ay) / G, _np(s.trace.ax) / G, lw=1, label=s.label)
    ax.axhline(0, color="0.6", lw=0.6)
    ax.axvline(0, color="0.6", lw=0.6)
    ax.set_xlabel("a_y [g] (> 0 right)")
    ax.set_ylabel("a_x [g] (> 0 accelerating)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("g-g diagram")
    return fig


def understeer_figure(runs, wheelbase: float, min_speed: float = 2.0) -> Figure:
    """Understeer: mean front road-wheel angle δ [deg] against a_y [g] (solid), and the
    kinematic (neutral-steer) angle L·r/V (dashed); the gap grows with a_y for an understeering
    car (δ = L/R + K·a_y, the single-track relation of `tvsjax.kpis`). Samples with
    V > `min_speed` m/s only."""
    fig, ax = new_figure((6.5, 4.8))
    for i, s in enumerate(_series(runs)):
        c = f"C{i % 10}"
        v = _speed(s.trace)
        keep = v > min_speed
        ay = _np(s.trace.ay)[keep] / G
        ax.plot(ay, np.rad2deg(_np(s.trace.delta)[keep]), ".", ms=2, color=c,
                label=f"{s.label}: δ")  # fmt: skip
        kin = wheelbase * _np(s.trace.r)[keep] / v[keep]
        ax.plot(ay, np.rad2deg(kin), "--", lw=0.8, color=c, label=f"{s.label}: L·r/V")
    ax.set_xlabel("a_y [g] (> 0 right)")
    ax.set_ylabel("road-wheel angle [deg]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"Understeer: steer vs lateral acceleration (L = {wheelbase:.3f} m)", fontsize=10)
    return fig


def power_figure(runs) -> Figure:
    """Battery power [kW] (top) and cumulative battery energy [kJ] (bottom) of each run;
    regeneration is negative."""
    fig, (a1, a2) = new_figure((8, 5), 2, 1, sharex=True)
    for i, s in enumerate(_series(runs)):
        c = f"C{i % 10}"
        t = _np(s.trace.t)
        a1.plot(t, _np(s.trace.power) / 1e3, color=c, label=s.label)
        a2.plot(t, _np(s.trace.energy) / 1e3, color=c, label=s.label)
    a1.set_ylabel("battery power [kW]")
    a2.set_ylabel("battery energy [kJ]")
    a2.set_xlabel("t [s]")
    for a in (a1, a2):
        a.axhline(0, color="0.6", lw=0.6)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    a1.set_title("Battery power and energy (regeneration < 0)")
    return fig


def _per_wheel_figure(tr, fields, ylabel, title, styles=None) -> Figure:
    fig, axes = new_figure((10, 6), 2, 2, sharex=True)
    t = _np(tr.t)
    for w, ax in enumerate(axes.flat):
        for name, label in fields:
            st = (styles or {}).get(name, {})
            ax.plot(t, _np(getattr(tr, name))[:, w], label=label, **st)
        ax.set_title(WHEELS[w], fontsize=9)
        ax.grid(True, alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    return fig


def torques_figure(tr) -> Figure:
    """Motor torque commands [N·m] with their bounds lb, ub (TVS_SPEC 7), per wheel."""
    return _per_wheel_figure(
        tr,
        [("torque", "T"), ("lb", "lb"), ("ub", "ub")],
        "torque [N·m]",
        "Motor torques and bounds",
        styles={"lb": {"ls": "--", "lw": 0.8}, "ub": {"ls": "--", "lw": 0.8}},
    )


def slips_figure(tr) -> Figure:
    """Slip ratio [-] and slip angle [deg] per wheel."""
    fig, axes = new_figure((8, 6), 2, 1, sharex=True)
    t = _np(tr.t)
    for w in range(4):
        axes[0].plot(t, _np(tr.slip)[:, w], label=WHEELS[w])
        axes[1].plot(t, np.rad2deg(_np(tr.alpha)[:, w]), label=WHEELS[w])
    axes[0].set_ylabel("slip ratio [-]")
    axes[1].set_ylabel("slip angle [deg]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    fig.suptitle("Slip ratios and slip angles")
    return fig


def utilisation_figure(tr) -> Figure:
    """Tire utilisation |F|/(μ·F_z) [-] per wheel (1 = at the plant tire's friction limit)."""
    fig, ax = new_figure((8, 4))
    t = _np(tr.t)
    for w in range(4):
        ax.plot(t, _np(tr.utilisation)[:, w], label=WHEELS[w])
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("utilisation [-]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    ax.set_title("Tire utilisation")
    return fig


# --- figures of tuning results ------------------------------------------------------------------


def spline_figure(curves: Sequence[tuple[str, Any]], v_max: float | None = None) -> Figure:
    """The friction-limited yaw-rate spline r_max(V) [rad/s] (TVS_SPEC 6) of several
    controllers: `curves` = [(label, ControllerParams)], the first one (the baseline) drawn
    wide and light so that a later curve equal to it stays visible on top of it; the lower
    panel shows each curve minus the first (an unchanged curve is a flat zero line, said so in
    its label)."""
    import jax

    from tvsjax.controller import yaw_rate_limit

    def native(cp):  # float64 controllers (tvsjax.export builds them so) in JAX's precision
        return jax.tree.map(lambda a: np.asarray(a, dtype=np.float32), cp)

    curves = [(label, native(cp)) for label, cp in curves]
    fig, (a1, a2) = new_figure((7.5, 5.5), 2, 1, sharex=True, height_ratios=(3, 1.4))
    cps = [cp for _, cp in curves]
    vmax = float(v_max if v_max is not None else max(float(np.asarray(cp.yaw_v)[-1]) for cp in cps))
    v = np.linspace(0.0, vmax, 300)
    ref = np.asarray(yaw_rate_limit(cps[0], v), dtype=float)
    marks = ("o", "s", "^", "D")
    for i, (label, cp) in enumerate(curves):
        y = np.asarray(yaw_rate_limit(cp, v), dtype=float)
        same = i > 0 and np.array_equal(np.asarray(cp.yaw_rmax), np.asarray(cps[0].yaw_rmax)) \
            and np.array_equal(np.asarray(cp.yaw_v), np.asarray(cps[0].yaw_v))  # fmt: skip
        lab = label + (" (unchanged: equal to " + curves[0][0] + ")" if same else "")
        style = dict(lw=6, alpha=0.35) if i == 0 else dict(lw=1.6, ls="--" if same else "-")
        (ln,) = a1.plot(v, y, color=f"C{i}", label=lab, **style)
        a1.plot(np.asarray(cp.yaw_v), np.asarray(cp.yaw_rmax), marks[i % 4], color=ln.get_color(),
                ms=5, mfc="none" if i == 0 else ln.get_color())  # fmt: skip
        if i > 0:
            a2.plot(v, y - ref, color=f"C{i}", label=lab)
    a2.axhline(0, color="0.5", lw=0.8)
    _min_span(a2, [line.get_ydata() for line in a2.lines], 0.02)
    a1.set_ylabel("r_max [rad/s]")
    a2.set_ylabel(f"minus {curves[0][0]}\n[rad/s]")
    a2.set_xlabel("speed [m/s]")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title("Friction-limited yaw-rate spline (markers: knots)")
    return fig


def curve_with_data_range_figure(
    x: np.ndarray,
    curves: Sequence[tuple[str, Callable[[np.ndarray], np.ndarray]]],
    data_range: tuple[float, float],
    *,
    points: tuple[np.ndarray, np.ndarray] | None = None,
    xlabel: str,
    ylabel: str,
    title: str,
) -> Figure:
    """A fitted curve (e.g. the cubic μ_y(F_z) of TVS_SPEC 4) drawn solid inside the range of
    the data it was fitted to and dotted outside it, labelled "extrapolated": a polynomial
    beyond its data is not physics. `points`: the data (x, y), drawn as dots."""
    fig, ax = new_figure((6.5, 4.5))
    lo, hi = data_range
    inside = (x >= lo) & (x <= hi)
    if points is not None:
        ax.plot(points[0], points[1], ".", color="0.4", ms=3, label="data")
    for i, (label, f) in enumerate(curves):
        y = np.asarray(f(x), dtype=float)
        c = f"C{i}"
        ax.plot(np.where(inside, x, np.nan), np.where(inside, y, np.nan), color=c, label=label)
        ax.plot(np.where(inside, np.nan, x), np.where(inside, np.nan, y), ":", color=c,
                label=f"{label}, extrapolated" if np.any(~inside) else None)  # fmt: skip
    ax.axvspan(lo, hi, color="C2", alpha=0.06, label="range of the data")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    return fig


# --- the file-writing functions (names and signatures as before) ---------------------------------


def path(runs, out: str | os.PathLike, reference=None) -> None:
    """Write `path_figure` to `out`."""
    save(path_figure(runs, reference), out)


def yaw_rate(runs, out: str | os.PathLike) -> None:
    """Write `yaw_rate_figure` to `out`."""
    save(yaw_rate_figure(runs), out)


def torques(tr, out: str | os.PathLike) -> None:
    """Write `torques_figure` to `out`."""
    save(torques_figure(tr), out)


def slips(tr, out: str | os.PathLike) -> None:
    """Write `slips_figure` to `out`."""
    save(slips_figure(tr), out)


def utilisation(tr, out: str | os.PathLike) -> None:
    """Write `utilisation_figure` to `out`."""
    save(utilisation_figure(tr), out)


def power(tr, out: str | os.PathLike) -> None:
    """Write `power_figure` of one run to `out`."""
    save(power_figure([("run", tr)]), out)


def speed(runs, out: str | os.PathLike) -> None:
    """Write `speed_figure` to `out`."""
    save(speed_figure(runs), out)


def gg(runs, out: str | os.PathLike) -> None:
    """Write `gg_figure` to `out`."""
    save(gg_figure(runs), out)


def understeer(runs, out: str | os.PathLike, wheelbase: float) -> None:
    """Write `understeer_figure` to `out`."""
    save(understeer_figure(runs, wheelbase), out)


EXTRA_FIGURES = ("speed.png", "gg.png", "understeer.png")
"""The figures `all_figures(..., extra=True)` writes besides the six per-run ones."""


def all_figures(label: str, tr, outdir: str | os.PathLike, *, extra: bool = False,
                wheelbase: float | None = None, reference=None) -> list[str]:  # fmt: skip
    """Write every per-run figure for one run into `outdir`; returns the file names.

    Always path, yaw_rate, torques, slips, utilisation and power; with `extra` also
    `EXTRA_FIGURES` (speed vs target, g-g, understeer; `wheelbase` [m] defaults to PER22's).
    `reference`: the manoeuvre's reference path (x, y) for path.png.
    """
    runs = [(label, tr)]
    figs: dict[str, Callable[[], Figure]] = {
        "path.png": lambda: path_figure(runs, reference),
        "yaw_rate.png": lambda: yaw_rate_figure(runs),
        "torques.png": lambda: torques_figure(tr),
        "slips.png": lambda: slips_figure(tr),
        "utilisation.png": lambda: utilisation_figure(tr),
        "power.png": lambda: power_figure(runs),
    }
    if extra:
        if wheelbase is None:
            from tvsjax.kinematics import Geometry

            wheelbase = float(Geometry.per22().wheelbase)
        figs["speed.png"] = lambda: speed_figure(runs)
        figs["gg.png"] = lambda: gg_figure(runs)
        figs["understeer.png"] = lambda: understeer_figure(runs, wheelbase)
    for name, make in figs.items():
        save(make(), os.path.join(outdir, name))
    return list(figs)
