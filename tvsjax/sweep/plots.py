"""Sweep figures: KPI against each parameter, heat maps of two-parameter grids, elasticity bars."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from tvsjax._io import save_figure
from tvsjax.kpis import KPI_UNITS
from tvsjax.sweep.spec import SweepSpec

if TYPE_CHECKING:  # annotation only: sensitivity imports this module
    from tvsjax.sweep.sensitivity import Sensitivities

# --- plots ---------------------------------------------------------------------------------------


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def figure_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def plot_kpi_vs_parameters(
    spec: SweepSpec, table: Mapping[str, np.ndarray], kpi: str, path: str | os.PathLike
) -> None:
    """Scatter of `kpi` against each parameter (one panel each; flagged runs in red)."""
    d = len(spec.parameters)
    cols = min(d, 3)
    rows = -(-d // cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    ok = np.asarray(table["status"]) == 0
    y = np.asarray(table[kpi], dtype=float)
    for j, p in enumerate(spec.parameters):
        ax = axes[j // cols][j % cols]
        x = np.asarray(table[p.name], dtype=float)
        ax.scatter(x[ok], y[ok], s=8, alpha=0.6, label="OK")
        if np.any(~ok):
            ax.scatter(
                x[~ok], y[~ok], s=10, alpha=0.8, color="tab:red", marker="x", label="flagged"
            )
        if p.scale == "log":
            ax.set_xscale("log")
        ax.set_xlabel(_label(p.name, p.unit))
        ax.set_ylabel(_label(kpi, KPI_UNITS[kpi]))
        ax.grid(True, alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7)
    for j in range(d, rows * cols):
        axes[j // cols][j % cols].set_visible(False)
    fig.suptitle(f"{kpi}: {spec.design} design, {spec.n} points")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def plot_heatmap(
    spec: SweepSpec, table: Mapping[str, np.ndarray], kpi: str, path: str | os.PathLike
) -> None:
    """Heat map of `kpi` over a two-parameter grid (first parameter on the y axis)."""
    p, q = spec.parameters
    z = np.asarray(table[kpi], dtype=float).reshape(p.points, q.points)
    xp = np.asarray(table[p.name]).reshape(p.points, q.points)[:, 0]
    xq = np.asarray(table[q.name]).reshape(p.points, q.points)[0, :]
    fig = Figure(figsize=(6, 4.6))
    ax = fig.subplots()
    mesh = ax.pcolormesh(xq, xp, z, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=_label(kpi, KPI_UNITS[kpi]))
    if q.scale == "log":
        ax.set_xscale("log")
    if p.scale == "log":
        ax.set_yscale("log")
    ax.set_xlabel(_label(q.name, q.unit))
    ax.set_ylabel(_label(p.name, p.unit))
    ax.set_title(f"{kpi} over the {p.points}x{q.points} grid")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def write_sweep_figures(
    spec: SweepSpec, table: Mapping[str, np.ndarray], outdir: str | os.PathLike
) -> list[str]:
    """KPI-vs-parameter scatters for every kept KPI, plus heat maps for a 2-parameter grid."""
    outdir = Path(outdir)
    files = []
    for k in spec.kpis:
        f = outdir / f"{figure_name(k)}_vs_parameters.png"
        plot_kpi_vs_parameters(spec, table, k, f)
        files.append(str(f.relative_to(outdir.parent)))
    if spec.design == "grid" and len(spec.parameters) == 2:
        for k in spec.kpis:
            f = outdir / f"heatmap_{figure_name(k)}.png"
            plot_heatmap(spec, table, k, f)
            files.append(str(f.relative_to(outdir.parent)))
    return files


def plot_tornado(sens: Sensitivities, kpi: str, path: str | os.PathLike) -> None:
    """Tornado chart of the elasticities of `kpi` (largest |e| on top)."""
    k = sens.kpis.index(kpi)
    e = sens.elasticity[k]
    order = sorted(range(len(sens.names)), key=lambda j: abs(e[j]) if np.isfinite(e[j]) else -1)
    fig = Figure(figsize=(6.5, 0.45 * len(order) + 1.6))
    ax = fig.subplots()
    vals = [e[j] if np.isfinite(e[j]) else 0.0 for j in order]
    colors = ["tab:blue" if v >= 0 else "tab:orange" for v in vals]
    ax.barh(range(len(order)), vals, color=colors)
    ax.set_yticks(range(len(order)), [sens.names[j] for j in order], fontsize=8)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel(f"elasticity of {kpi}: (dK/K) / (dp/p)")
    ax.set_title(f"{kpi} = {sens.kpi_values[k]:.4g} {KPI_UNITS[kpi]} ({sens.mode})", fontsize=9)
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
