"""`tvsjax estimate-friction`: road-friction class from a log or a simulate run directory.

    tvsjax estimate-friction LOG.csv|RUN_DIR --out DIR [--car per22|seed003] [--force]

Runs the seed-003 estimator (`tvsjax.estimation.friction`: normalised cornering stiffness C₀ by
RLS with steering-rate forgetting, classified with hysteresis) on each log and writes into DIR
`estimate/<name>.csv`, `summary.json` and `figures/<name>.png` (`tvsjax.estimation.
friction_logs`). Logs need the channels t, ay, r, vx and delta or steer_wheel (SI units);
with PER22's motor torques (torque_fl … torque_rr, as `tvsjax simulate` writes them) the
torque-vectoring yaw moment is taken out of the force balance.
"""

from __future__ import annotations

from pathlib import Path

from tvsjax.cli.args import add_run_dir_args

CARS = ("per22", "seed003")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "estimate-friction",
        help="estimate the road friction class from a CSV log or a simulate run directory",
        description="Estimate the road's normalised cornering stiffness C0 and friction class "
        "(seed 003: RLS with steering-rate forgetting, excitation and linearity gates, "
        "classification with hysteresis) from a CSV log (channels t [s], ay [m/s^2], r "
        "[rad/s], vx [m/s], delta or steer_wheel [rad]; optional mz_long [m^2/s^2] or the "
        "motor torques torque_fl..torque_rr [N m] for the torque-vectoring yaw moment) or "
        "from every time series of a 'tvsjax simulate' run directory. Writes "
        "DIR/estimate/<name>.csv (the estimate trace), DIR/summary.json (class, C0, "
        "validity, status counts) and "
        "DIR/figures/<name>.png. A log without enough excitation gets the class 'not enough "
        "excitation', never a made-up value.",
    )
    p.add_argument("source", type=Path, metavar="LOG.csv|RUN_DIR")
    add_run_dir_args(p, out_help="output directory (a new or empty one; --force replaces it)")
    p.add_argument(
        "--car",
        choices=CARS,
        default="per22",
        help="the car that made the log (its geometry, inertia, tire and steering model; "
        "default per22)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_estimate)


def _estimate(args) -> int:
    from tvsjax import controller, dynamics
    from tvsjax._version import __version__
    from tvsjax.estimation import friction, friction_logs

    logs = friction_logs.find_logs(args.source)
    rd = friction_logs.open_report(args.out, args.source, force=args.force)
    if args.car == "seed003":
        plant, ctrl = friction.seed003_vehicle(), None  # no torque vectoring
    else:
        plant, ctrl = dynamics.PlantParams.per22(), controller.ControllerParams.per22()
    params = friction.FrictionEstimatorParams.from_plant(plant)
    try:
        results = friction_logs.run_logs(logs, params, plant.steering, ctrl)
    except BaseException:
        rd.discard()
        raise
    meta = {"tvsjax_version": __version__, "source": str(args.source), "car": args.car}
    friction_logs.write_report(rd, results, params, meta, figures=not args.no_figures)
    for name, _, _, s in results:
        print(
            f"{name}: {s['class']} (C0 = {s['c0_final']:.2f} 1/rad, friction scale "
            f"{s['mu_est_final']:.2f}, updating {100 * s['updating_share']:.0f} % of samples)"
        )
    print(f"wrote {args.out}")
    return 0
