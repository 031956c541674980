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

from tvsjax._errors import UserError
from tvsjax.cli.args import add_run_dir_args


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
    add_run_dir_args(s, out_help="output directory (a new or empty one; --force replaces a run)")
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
    add_run_dir_args(f, out_help="output directory (a new or empty one; --force replaces a run)")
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
    add_run_dir_args(pl, out_help="output directory (a new or empty one; --force replaces a run)")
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


def _staged(args, kind: str, *key: object):
    """The staged run directory of a tire job at --out (validated now, moved into place when
    the `with` block ends without an error)."""
    import hashlib

    from tvsjax.rundir import RunDir

    h = hashlib.sha256(repr((kind, *key)).encode()).hexdigest()
    return RunDir.staged(args.out, kind=kind, job_hash=h, force=args.force)


# --- synth ----------------------------------------------------------------------------------


def _synth(args) -> int:
    from tvsjax.tiredata import synthetic

    if not args.noise >= 0:
        raise UserError(f"--noise must be >= 0, got {args.noise}")
    key = (args.seed, args.size, args.format, args.units, args.noise)
    with _staged(args, "tire-synth", *key) as rd:
        paths = synthetic.generate(
            rd.path,
            seed=args.seed,
            size=args.size,
            formats=tuple(args.format),
            units=tuple(args.units),
            noise=args.noise,
        )
        names = [p.relative_to(rd.path) for p in paths]
    for p in names:
        print(args.out / p)
    print(args.out / "truth.json")
    return 0


# --- fit ------------------------------------------------------------------------------------


def _fit(args) -> int:
    from tvsjax import tire
    from tvsjax.app.tire_figures import fit_figures
    from tvsjax.tiredata import fit as tirefit
    from tvsjax.tiredata import ttc

    rd = _staged(args, "tire-fit", *(str(f) for f in args.files), args.steps, args.lr)
    try:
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
    except BaseException:
        rd.discard()
        raise
    # everything computed: now write
    out = args.out
    with rd:
        tire.save_params(fit.params, rd.file("tire_params.json"))
        tire.save_params(fit.binned.params, rd.file("tire_params_binned.json"))
        tables = {"binned": fit.binned.tables}
        if fit.gradient is not None:
            tables["gradient"] = tirefit.per_tables(fit.gradient.params)
        rd.write_json("per_tables.json", tables)
        rd.write_json("fit_report.json", fit.report)
        for name, fig in figs.items():
            rd.save_figure(name, fig, dpi=110)
    e = fit.report["errors"]
    for m, v in e.items():
        o = v["overall"]
        print(f"{m:9s} RMS |dF| {o['rms']:.1f} N (F_x {o['rms_fx']:.1f}, F_y {o['rms_fy']:.1f}), "
              f"max {o['max']:.1f} N over {o['n']} samples")  # fmt: skip
    print(f"wrote {out}/tire_params.json, fit_report.json, per_tables.json" + (
        f" and {len(figs)} plots" if figs else ""))  # fmt: skip
    return 0


# --- plot -----------------------------------------------------------------------------------


def _plot(args) -> int:
    from tvsjax import tire
    from tvsjax.app.tire_figures import curve_figures

    if args.params is None:
        params, name = tire.TireParams.per22(), "PER22"
    else:
        params, name = tire.load_params(args.params), args.params.name
    figs = curve_figures(params, name)
    with _staged(args, "tire-plot", name) as rd:
        for fname, f in figs.items():
            rd.save_figure(fname, f, dpi=110)
    for fname in figs:
        print(args.out / fname)
    return 0
