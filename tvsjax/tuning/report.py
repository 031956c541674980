"""Reports of a tuning job: controller dictionaries, knot movement, figures (PNG).

Figures are built on `matplotlib.figure.Figure` (no global backend switch, issue 9).
"""

from __future__ import annotations

import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import _programs
from tvsjax import params as _params
from tvsjax import simulate as _sim
from tvsjax._io import save_figure
from tvsjax.controller import ControllerParams, yaw_limit_table, yaw_rate_limit


def _plain(a) -> Any:
    """A leaf as plain Python numbers; float32 values by their shortest float32 decimal
    (so PER's 3.461 stays 3.461 instead of 3.4609999656677246)."""
    a = np.asarray(a)
    if a.dtype == np.float32:
        return np.asarray([float(str(x)) for x in a.ravel()]).reshape(a.shape).tolist()
    return a.tolist()


def controller_dict(cp: ControllerParams) -> dict[str, Any]:
    """Every ControllerParams leaf by dotted name, as plain numbers/lists. With the friction
    form, `yaw_rmax` holds the ceiling sampled at PER's knots `yaw_v`, so that the export to
    PER's `max_yaw_field` carries the tuned limit for either form."""
    out = {n: _plain(_params.get(cp, n)) for n in _params.leaf_names(cp)}
    if cp.yaw_form == "friction":
        out["yaw_rmax"] = _plain(yaw_limit_table(cp))
    return out


def controller_static(cp: ControllerParams) -> dict[str, Any]:
    """The static (non-array) controller settings, as the TOML `[controller]` keys."""
    return {"yaw_form": cp.yaw_form, "power_row": cp.power_row, "power_speed": cp.power_speed,
            "allocation_mode": cp.allocation_mode, "period": float(cp.period)}


def knot_movement(cp0: ControllerParams, cp1: ControllerParams) -> dict[str, Any]:
    """How far the yaw limit moved: the ceiling at PER's knots before/after [rad/s] and the
    relative change per knot, and for the friction form the μ(V) knots and c as well."""
    r0, r1 = np.asarray(yaw_limit_table(cp0)), np.asarray(yaw_limit_table(cp1))
    out = {"v": _plain(cp0.yaw_v), "r_max_baseline": _plain(r0), "r_max_tuned": _plain(r1),
           "relative_change": [float(x) for x in (r1 - r0) / r0]}
    if cp0.yaw_form == "friction":
        out["mu_baseline"] = _plain(cp0.yaw_mu)
        out["mu_tuned"] = _plain(cp1.yaw_mu)
        out["c"] = [float(cp0.yaw_c), float(cp1.yaw_c)]
    return out


def _traces_impl(scenarios, sim_config):
    trace = jax.vmap(lambda s: _sim.simulate(s, sim_config))(scenarios).trace
    return {"t": trace.t, "r": trace.r, "r_ref": trace.r_ref}  # what the figure plots


_traces = _programs.jit(_traces_impl, "tuner-traces")
"""The before/after time series' closed loop; kept in the program cache between jobs where the
entry point enabled it (`tvsjax._programs`; the CLI does), so a warm job does not trace it."""


def figures(out_dir, history, cp0, cp1, held, sim_config):
    """loss_history.png, spline.png and timeseries_before_after.png in `out_dir`."""
    from matplotlib.figure import Figure

    from tvsjax.devices import take_rows

    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    ax.plot([h["step"] for h in history], [h["loss"] for h in history], label="training")
    ev = [h for h in history if "heldout" in h]
    ax.plot([h["step"] for h in ev], [h["heldout"] for h in ev], "o-", label="held-out")
    ax.set_xlabel("step")
    ax.set_ylabel("objective")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("Tuning loss")
    save_figure(fig, os.path.join(out_dir, "loss_history.png"), dpi=110)

    v = np.linspace(1.0, float(cp0.yaw_v[-1]), 200)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    ax.plot(v, np.asarray(yaw_rate_limit(cp0, v)), label="baseline")
    ax.plot(v, np.asarray(yaw_rate_limit(cp1, v)), label="tuned")
    ax.plot(np.asarray(cp0.yaw_v), np.asarray(yaw_limit_table(cp0)), "o", color="C0")
    ax.plot(np.asarray(cp1.yaw_v), np.asarray(yaw_limit_table(cp1)), "s", color="C1")
    ax.set_xlabel("speed [m/s]")
    ax.set_ylabel("r_max [rad/s]")
    ax.set_ylim(0.0, 3.0)
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(f"Yaw-rate limit ({cp0.yaw_form} form; markers: PER's knots)")
    save_figure(fig, os.path.join(out_dir, "spline.png"), dpi=110)

    n = min(2, len(held.names))
    sc = take_rows(held.scenarios, np.arange(n))
    before = _traces(sc, sim_config)
    tuned = eqx.tree_at(lambda s: s.controller, sc,
                        jax.tree.map(lambda a: jnp.stack([a] * n), cp1))
    after = _traces(tuned, sim_config)
    fig = Figure(figsize=(8, 3.2 * n))
    axes = fig.subplots(n, 1, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        t = np.asarray(before["t"][i])
        ax.plot(t, np.asarray(before["r"][i]), label="baseline r")
        ax.plot(t, np.asarray(before["r_ref"][i]), "--", lw=1, label="baseline r_ref")
        ax.plot(t, np.asarray(after["r"][i]), label="tuned r")
        ax.plot(t, np.asarray(after["r_ref"][i]), "--", lw=1, label="tuned r_ref")
        ax.set_title(held.names[i], fontsize=9)
        ax.set_ylabel("yaw rate [rad/s]")
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, os.path.join(out_dir, "timeseries_before_after.png"), dpi=110)
