"""`tvsjax criteria`: seed 001's vehicle-behaviour criteria from a run directory or a CSV log.

    tvsjax criteria RUN_DIR --out DIR [--force] [--estimate] [--no-figures]
    tvsjax criteria LOG.csv --kind KIND --out DIR [--t-event S] [--estimate]

RUN_DIR is a `tvsjax simulate` run directory (its summary.json names each run's manoeuvre
kind and builder arguments; the time series are `timeseries/<name>.csv`). A CSV log has a
header row with the same channel names (`tvsjax.criteria.channels`) and needs `--kind`.
`--estimate` fills the sideslip and tire forces a car does not log from the UKF
(`tvsjax.estimation.ukf`, PER22 configuration). Writes criteria.json, criteria.csv (with
units) and figures/<run>/*.png, atomically (nothing is written if any log is bad).
"""

from __future__ import annotations

from pathlib import Path

from tvsjax.cli.args import add_run_dir_args


def register(subparsers) -> None:
    from tvsjax.criteria.evaluate import KIND_CRITERIA

    p = subparsers.add_parser(
        "criteria",
        help="vehicle-behaviour criteria (seed 001) from a run directory or a CSV log",
        description="Compute the steering-robot test criteria of seed 001 (cornering "
        "stiffness, slip curve and lateral-force stability, understeer gradient, ISO 7401 "
        "yaw response, responsiveness, friction from braking, split-mu statistics, FMVSS 126 "
        "metrics) from a 'tvsjax simulate' run directory or a measured CSV log with the same "
        "channel names; write a table (JSON and CSV with units) and figures.",
    )
    p.add_argument("source", type=Path, metavar="RUN_DIR|LOG.csv")
    add_run_dir_args(p, out_help="output directory (a new or empty one; --force replaces it)")
    p.add_argument(
        "--kind",
        choices=sorted(KIND_CRITERIA),
        default=None,
        metavar="KIND",
        help="test procedure of a CSV log (run directories name their own): "
        + ", ".join(sorted(KIND_CRITERIA)),
    )
    p.add_argument(
        "--t-event", type=float, default=None, help="steer onset [s] of a CSV log (else detected)"
    )
    p.add_argument(
        "--estimate",
        action="store_true",
        help="estimate v_y, slip angles and tire forces with the UKF where the log lacks them",
    )
    p.add_argument("--no-figures", action="store_true", help="write the table only")
    p.set_defaults(func=_criteria)


def _criteria(args) -> int:
    from tvsjax._errors import UserError
    from tvsjax.criteria import report
    from tvsjax.criteria.cli_inputs import inputs_from_path

    runs = inputs_from_path(args.source, kind=args.kind, t_event=args.t_event)
    if args.estimate:
        for r in runs:
            if r.log.fy is None or r.log.vy is None:
                r.log = report.with_estimates(r.log)
                r.notes.append("vy, alpha, fy, fz estimated by the UKF (PER22 configuration)")
    if not runs:
        raise UserError(f"{args.source}: no runs with criteria")
    doc = report.criteria_report(
        runs,
        args.out,
        force=args.force,
        figures=not args.no_figures,
        meta={"source": str(args.source)},
    )
    for r in doc["runs"]:
        for crit, vals in r["criteria"].items():
            main = ", ".join(
                f"{k}={v['value']:.4g} {v['unit']}"
                for k, v in list(vals.items())[:4]
                if v["value"] is not None
            )
            print(f"{r['name']:24s} {crit:28s} {main}")
    print(f"wrote {args.out} (criteria.json, criteria.csv, figures/)")
    return 0
