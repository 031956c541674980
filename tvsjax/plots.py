"""Figures of simulated runs (matplotlib, Agg backend, PNG written atomically).

Each function takes one run's `Trace` (NumPy or JAX arrays, no batch axis) or a list of
(label, Trace) pairs and writes one PNG. Wheel order FL, FR, RL, RR throughout.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tvsjax._io import save_figure  # noqa: E402

WHEELS = ("FL", "FR", "RL", "RR")


def _np(x):
    return np.asarray(x)


def path(runs: Sequence[tuple[str, object]], out: str | os.PathLike) -> None:
    """Ground-frame path (x forward, y right: plotted with y downwards, as seen from above)."""
    fig, ax = plt.subplots(figsize=(6, 5))
    for label, tr in runs:
        ax.plot(_np(tr.x), _np(tr.y), label=label)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m] (right)")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Path")
    save_figure(fig, out, dpi=110)


def yaw_rate(runs: Sequence[tuple[str, object]], out: str | os.PathLike) -> None:
    """Yaw rate against its reference (r_ref, dashed) and the unlimited r_des (dotted)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (label, tr) in enumerate(runs):
        c = f"C{i % 10}"
        t = _np(tr.t)
        ax.plot(t, _np(tr.r), color=c, label=f"{label} r")
        ax.plot(t, _np(tr.r_ref), color=c, ls="--", lw=1, label=f"{label} r_ref")
        ax.plot(t, _np(tr.r_des), color=c, ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("yaw rate [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Yaw rate vs reference (dotted: r_des before the friction limit)")
    save_figure(fig, out, dpi=110)


def _per_wheel(tr, fields, ylabel, title, out, styles=None):
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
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
    fig.tight_layout()
    save_figure(fig, out, dpi=110)


def torques(tr, out: str | os.PathLike) -> None:
    """Motor torque commands with their bounds lb, ub (TVS_SPEC 7)."""
    _per_wheel(
        tr,
        [("torque", "T"), ("lb", "lb"), ("ub", "ub")],
        "torque [N·m]",
        "Motor torques and bounds",
        out,
        styles={"lb": {"ls": "--", "lw": 0.8}, "ub": {"ls": "--", "lw": 0.8}},
    )


def slips(tr, out: str | os.PathLike) -> None:
    """Slip ratio and slip angle per wheel."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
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
    save_figure(fig, out, dpi=110)


def utilisation(tr, out: str | os.PathLike) -> None:
    """Tire utilisation |F|/(μ·F_z) per wheel (1 = at the friction limit)."""
    fig, ax = plt.subplots(figsize=(8, 4))
    t = _np(tr.t)
    for w in range(4):
        ax.plot(t, _np(tr.utilisation)[:, w], label=WHEELS[w])
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("utilisation [-]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    ax.set_title("Tire utilisation")
    save_figure(fig, out, dpi=110)


def power(tr, out: str | os.PathLike) -> None:
    """Battery power and cumulative energy."""
    fig, ax = plt.subplots(figsize=(8, 4))
    t = _np(tr.t)
    ax.plot(t, _np(tr.power) / 1e3, label="battery power")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("power [kW]")
    ax2 = ax.twinx()
    ax2.plot(t, _np(tr.energy) / 1e3, color="C1", label="energy")
    ax2.set_ylabel("energy [kJ]")
    ax.grid(True, alpha=0.3)
    ax.set_title("Battery power and energy")
    save_figure(fig, out, dpi=110)


def all_figures(label: str, tr, outdir: str | os.PathLike) -> list[str]:
    """Write every per-run figure for one run into `outdir`; returns the file names."""
    names = {
        "path.png": lambda p: path([(label, tr)], p),
        "yaw_rate.png": lambda p: yaw_rate([(label, tr)], p),
        "torques.png": lambda p: torques(tr, p),
        "slips.png": lambda p: slips(tr, p),
        "utilisation.png": lambda p: utilisation(tr, p),
        "power.png": lambda p: power(tr, p),
    }
    for name, fn in names.items():
        fn(os.path.join(outdir, name))
    return list(names)
