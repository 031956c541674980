"""Tire figures: a fit against its data, load dependence of the fitted coefficients, the
curves of a parameter set. Built on `matplotlib.figure.Figure` (no pyplot, no backend change);
each function returns {file name: Figure} or a Figure for the caller to save.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

__all__ = ["PLOT_LOADS", "curve_figures", "fit_figures", "load_dependence_figure"]

PLOT_LOADS = (222.0, 445.0, 667.0, 890.0, 1112.0)
"""Vertical loads [N] of the curve plots (the TTC programme's nominal loads)."""


def _model_curves(params, fz, alpha=None, slip=None):
    from tvsjax import tire

    fz = np.asarray(fz, dtype=float)
    alpha = np.zeros_like(fz) if alpha is None else alpha
    slip = np.zeros_like(fz) if slip is None else slip
    fx, fy = tire.tire_forces(params, fz, alpha, slip)
    return np.asarray(fx), np.asarray(fy)


def fit_figures(fit, data) -> dict:
    """Figures of a `TireFit` against its data: {file name: matplotlib Figure}."""
    from tvsjax import tire
    from tvsjax.tiredata import fit as tirefit

    figs = {}
    centers = np.array(fit.report["load_bins"], dtype=float)
    models = [("binned (PER)", fit.binned.params, "C1")]
    if fit.gradient is not None:
        models.append(("gradient", fit.gradient.params, "C3"))
    types = data.run_type()
    flat = np.abs(data.camber) < np.radians(0.5)
    nb = centers.size
    fig = Figure(figsize=(3.2 * nb, 6.4))
    axes = fig.subplots(2, nb, squeeze=False)
    for j, fzb in enumerate(centers):
        inb = np.abs(data.fz - fzb) <= tirefit.BIN_TOL * fzb
        ax = axes[0, j]
        m = inb & flat & (types != "drive-brake") & (np.abs(data.slip) < 0.01)
        ax.plot(np.degrees(data.alpha[m]), data.fy[m], ".", ms=1.5, color="0.6", label="data")
        a = np.radians(np.linspace(-13, 13, 261))
        for name, p, col in models:
            ax.plot(np.degrees(a), _model_curves(p, np.full_like(a, fzb), alpha=a)[1], col,
                    label=name)  # fmt: skip
        ax.set_title(f"F_z = {fzb:.0f} N")
        ax.set_xlabel("alpha [deg]")
        ax.grid(alpha=0.3)
        ax = axes[1, j]
        m = inb & flat & (types != "cornering") & (np.abs(data.alpha) < np.radians(0.5))
        ax.plot(data.slip[m], data.fx[m], ".", ms=1.5, color="0.6", label="data")
        s = np.linspace(-0.2, 0.2, 201)
        for name, p, col in models:
            ax.plot(s, _model_curves(p, np.full_like(s, fzb), slip=s)[0], col, label=name)
        ax.set_xlabel("slip ratio S [-]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("F_y [N] (S = 0, |IA| < 0.5 deg)")
    axes[1, 0].set_ylabel("F_x [N] (alpha = 0, |IA| < 0.5 deg)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Tire fit: data vs model per load bin")
    fig.tight_layout()
    figs["force_slip_bins.png"] = fig

    bins = fit.binned.bins
    est = {k: np.array([b[k] for b in bins], dtype=float) for k in ("c", "mu_y", "kx", "mu_x")}
    figs["load_dependence.png"] = load_dependence_figure(
        [(n, p, c) for n, p, c in models], centers, est
    )

    fig = Figure(figsize=(5.5 * len(models), 4.2))
    axes = fig.subplots(1, len(models), squeeze=False)
    mask = tirefit.default_mask(data, fit.binned.params)
    rng = np.random.default_rng(0)
    idx = np.flatnonzero(mask)
    idx = rng.choice(idx, size=min(idx.size, 20000), replace=False) if idx.size else idx
    for ax, (name, p, col) in zip(axes[0], models, strict=True):
        k, r = tirefit.nondimensional(
            p, data.fz[idx], data.alpha[idx], data.slip[idx], data.fx[idx], data.fy[idx]
        )
        ax.plot(k, r, ".", ms=1, color="0.6", label="data (under this fit's mu, C, k_x)")
        kk = np.linspace(0, max(6.0, float(np.nanpercentile(k, 99.5))), 300)
        ax.plot(kk, np.asarray(tire.resultant(p, kk)), col, label=f"R(k) - R(0), {name}")
        ax.axvline(float(tire.k_peak(p)), color=col, ls=":", lw=1)
        ax.set_xlabel("combined slip k [-]")
        ax.set_ylabel("R [-]")
        ax.set_ylim(0, 1.4)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    figs["resultant.png"] = fig
    return figs


def load_dependence_figure(models, centers=None, est=None):
    """μ_x, μ_y, C and k_x against F_z for each (name, params, colour); `est`: per-bin
    estimates (keys c, mu_y, kx, mu_x) drawn as markers at `centers`."""
    from tvsjax import tire

    fz = np.linspace(50.0, 1300.0, 200)
    fig = Figure(figsize=(9, 7))
    axes = fig.subplots(2, 2)
    panels = [
        (axes[0, 0], "mu_y", tire.muy, "mu_y [-]"),
        (axes[0, 1], "mu_x", tire.mux, "mu_x [-]"),
        (axes[1, 0], "c", tire.cornering_stiffness, "C [N/rad]"),
        (axes[1, 1], "kx", tire.kx, "k_x [N/unit slip]"),
    ]
    for ax, key, fn, label in panels:
        for name, p, col in models:
            ax.plot(fz, np.asarray(fn(p, fz)), col, label=name)
            if key in ("c", "kx"):
                a, b, c, d = (float(v) for v in np.asarray(p.r_coef))
                r0 = a * b + c * d
                ax.plot(fz, r0 * np.asarray(fn(p, fz)), col, ls="--", lw=1,
                        label=f"R'(0) x {key} ({name}): small-slip slope")  # fmt: skip
        if est is not None and centers is not None:
            ax.plot(centers, est[key], "ko", ms=4, label="per-bin data estimate")
        ax.set_xlabel("F_z [N]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def curve_figures(params, name: str) -> dict[str, Figure]:
    """Force-slip curves, combined-slip curves, load dependence and R(k) of `params`."""
    from tvsjax import tire

    figs = {"load_dependence.png": load_dependence_figure([(name, params, "C0")])}
    fig = Figure(figsize=(14, 4.2))
    axes = fig.subplots(1, 3)
    a = np.radians(np.linspace(-15, 15, 301))
    s = np.linspace(-0.25, 0.25, 301)
    for fz in PLOT_LOADS:
        axes[0].plot(np.degrees(a), _model_curves(params, np.full_like(a, fz), alpha=a)[1],
                     label=f"{fz:.0f} N")  # fmt: skip
        axes[1].plot(s, _model_curves(params, np.full_like(s, fz), slip=s)[0])
    fz = 667.0
    for deg in (0, 2, 4, 6, 8, 12):
        al = np.full_like(s, np.radians(deg))
        fx, fy = _model_curves(params, np.full_like(s, fz), alpha=al, slip=s)
        axes[2].plot(fy, fx, label=f"alpha {deg} deg")
    axes[0].set(xlabel="alpha [deg]", ylabel="F_y [N] (S = 0)", title=f"{name}: lateral")
    axes[1].set(xlabel="slip ratio S [-]", ylabel="F_x [N] (alpha = 0)", title="longitudinal")
    axes[2].set(xlabel="F_y [N]", ylabel="F_x [N]", title=f"combined, F_z = {fz:.0f} N")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    figs["tire_curves.png"] = fig
    fig = Figure(figsize=(5.5, 4.2))
    ax = fig.subplots()
    k = np.linspace(0, 10, 400)
    ax.plot(k, np.asarray(tire.resultant(params, k)), "C0", label="R(k) - R(0)")
    ax.axvline(float(tire.k_peak(params)), color="C0", ls=":", label="peak")
    ax.set(xlabel="combined slip k [-]", ylabel="R [-]", title=f"{name}: resultant")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    figs["resultant.png"] = fig
    return figs
