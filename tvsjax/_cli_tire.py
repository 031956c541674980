"""`tvsjax tire`: synthetic TTC runs, tire fitting, tire curves.

    tvsjax tire synth --out DIR            write synthetic Calspan-like runs (+ truth.json)
    tvsjax tire fit FILES... --out DIR     PER's binned fit + gradient fit, report, plots
    tvsjax tire plot [PARAMS] --out DIR    curves of a parameter file (default: PER22)

Every command reads and checks all its input before it writes anything, and every file is
written atomically, so a failed command leaves no partial output.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tvsjax._errors import UserError

PLOT_LOADS = (222.0, 445.0, 667.0, 890.0, 1112.0)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tire",
        help="tire data, fitting and curves (Calspan/TTC)",
        description="Tire model jobs: synthetic Calspan/TTC runs, fitting the Radt/Milliken "
        "model to test data (PER's binned procedure and a global gradient fit), and plots.",
    )
    sub = p.add_subparsers(dest="tire_command", metavar="SUBCOMMAND")
    sub.required = True

    s = sub.add_parser(
        "synth",
        help="write synthetic Calspan-like runs from a Magic Formula truth tire",
        description="Write a cornering run (slip-angle sweeps at 5 loads and 3 cambers) and a "
        "drive/brake run (slip-ratio sweeps at 3 slip angles) as TTC files, from a known "
        "Magic Formula truth tire (saved in truth.json), 100 Hz with sensor noise.",
    )
    s.add_argument("--out", required=True, type=Path, help="output directory")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--size", choices=("full", "small"), default="full", help="programme size")
    s.add_argument(
        "--format", nargs="+", choices=("dat", "mat"), default=["dat"], help="file format(s)"
    )
    s.add_argument(
        "--units", nargs="+", choices=("SI", "USCS"), default=["SI"], help="unit system(s)"
    )
    s.add_argument("--noise", type=float, default=1.0, help="sensor noise scale (0: none)")
    s.set_defaults(func=_synth)

    f = sub.add_parser(
        "fit",
        help="fit the tire model to Calspan/TTC runs (.dat/.mat)",
        description="Load the runs, fit PER's binned tables (TVS_SPEC 4), then all "
        "coefficients by gradient descent from there. Writes tire_params.json (the best fit, "
        "loadable with tvsjax.tire.load_params), tire_params_binned.json, per_tables.json "
        "(PER's startup.m names), fit_report.json (RMS/max errors per load bin for both "
        "methods) and PNG plots.",
    )
    f.add_argument("files", nargs="+", type=Path, help="TTC run files (.dat or .mat)")
    f.add_argument("--out", required=True, type=Path, help="output directory")
    f.add_argument("--steps", type=int, default=2000, help="Adam steps (0: binned fit only)")
    f.add_argument("--lr", type=float, default=0.02, help="peak learning rate (default 0.02)")
    f.add_argument(
        "--load-bins",
        type=_float_list,
        default=None,
        help="nominal loads in N, comma separated (default: detected from the data)",
    )
    f.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.set_defaults(func=_fit)

    pl = sub.add_parser(
        "plot",
        help="plot the curves of a tire parameter file",
        description="Force-slip curves, load dependence and R(k) of a parameter file written "
        "by 'tvsjax tire fit' (or tvsjax.tire.save_params); without a file, PER22's.",
    )
    pl.add_argument("params", nargs="?", type=Path, help="tire parameter JSON (default PER22)")
    pl.add_argument("--out", required=True, type=Path, help="output directory")
    pl.set_defaults(func=_plot)


def _float_list(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected loads in N separated by commas, got {text!r}"
        ) from None
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"loads must be positive numbers, got {text!r}")
    return vals


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")


# --- synth ----------------------------------------------------------------------------------


def _synth(args) -> int:
    from tvsjax.tiredata import synthetic

    _check_out(args.out)
    if not args.noise >= 0:
        raise UserError(f"--noise must be >= 0, got {args.noise}")
    paths = synthetic.generate(
        args.out,
        seed=args.seed,
        size=args.size,
        formats=tuple(args.format),
        units=tuple(args.units),
        noise=args.noise,
    )
    for p in paths:
        print(p)
    print(args.out / "truth.json")
    return 0


# --- fit ------------------------------------------------------------------------------------


def _fit(args) -> int:
    from tvsjax import tire
    from tvsjax._io import save_figure, write_json
    from tvsjax.tiredata import fit as tirefit
    from tvsjax.tiredata import ttc

    _check_out(args.out)
    if args.steps < 0:
        raise UserError(f"--steps must be >= 0, got {args.steps}")
    data = ttc.load_runs(args.files)
    for r in data.runs:
        print(f"{r.file}: {r.n_rows} samples, {r.run_type}, {r.units}; " + "; ".join(r.notes))
    fit = tirefit.fit_tire(
        data,
        load_bins=args.load_bins,
        steps=args.steps,
        learning_rate=args.lr,
        progress=not args.no_progress,
    )
    figs = {} if args.no_plots else fit_figures(fit, data)
    # everything computed: now write
    out = args.out
    tire.save_params(fit.params, out / "tire_params.json")
    tire.save_params(fit.binned.params, out / "tire_params_binned.json")
    tables = {"binned": fit.binned.tables}
    if fit.gradient is not None:
        tables["gradient"] = tirefit.per_tables(fit.gradient.params)
    write_json(out / "per_tables.json", tables)
    write_json(out / "fit_report.json", fit.report)
    for name, fig in figs.items():
        save_figure(fig, out / name, dpi=110)
    e = fit.report["errors"]
    for m, v in e.items():
        o = v["overall"]
        print(f"{m:9s} RMS |dF| {o['rms']:.1f} N (F_x {o['rms_fx']:.1f}, F_y {o['rms_fy']:.1f}), "
              f"max {o['max']:.1f} N over {o['n']} samples")  # fmt: skip
    print(f"wrote {out}/tire_params.json, fit_report.json, per_tables.json" + (
        f" and {len(figs)} plots" if figs else ""))  # fmt: skip
    return 0


def _model_curves(params, fz, alpha=None, slip=None):
    from tvsjax import tire

    fz = np.asarray(fz, dtype=float)
    alpha = np.zeros_like(fz) if alpha is None else alpha
    slip = np.zeros_like(fz) if slip is None else slip
    fx, fy = tire.tire_forces(params, fz, alpha, slip)
    return np.asarray(fx), np.asarray(fy)


def fit_figures(fit, data) -> dict:
    """Figures of a `TireFit` against its data: {file name: matplotlib Figure}."""
    import matplotlib.pyplot as plt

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
    fig, axes = plt.subplots(2, nb, figsize=(3.2 * nb, 6.4), squeeze=False)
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

    fig, axes = plt.subplots(1, len(models), figsize=(5.5 * len(models), 4.2), squeeze=False)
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
    import matplotlib.pyplot as plt

    from tvsjax import tire

    fz = np.linspace(50.0, 1300.0, 200)
    fig, axes = plt.subplots(2, 2, figsize=(9, 7))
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


# --- plot -----------------------------------------------------------------------------------


def _plot(args) -> int:
    import matplotlib.pyplot as plt

    from tvsjax import tire
    from tvsjax._io import save_figure

    _check_out(args.out)
    if args.params is None:
        params, name = tire.TireParams.per22(), "PER22"
    else:
        params, name = tire.load_params(args.params), args.params.name
    figs = {"load_dependence.png": load_dependence_figure([(name, params, "C0")])}
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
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
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    k = np.linspace(0, 10, 400)
    ax.plot(k, np.asarray(tire.resultant(params, k)), "C0", label="R(k) - R(0)")
    ax.axvline(float(tire.k_peak(params)), color="C0", ls=":", label="peak")
    ax.set(xlabel="combined slip k [-]", ylabel="R [-]", title=f"{name}: resultant")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    figs["resultant.png"] = fig
    for fname, f in figs.items():
        save_figure(f, args.out / fname, dpi=110)
        print(args.out / fname)
    return 0
