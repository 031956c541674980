"""`tvsjax tune`: the tuning job (tvsjax.tune) from the command line."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune",
        help="tune the controller's gains, yaw-limit spline and K_u by gradient descent",
        description=(
            "Tune the PER22 controller through the closed-loop simulation (differentiable "
            "allocator, optax Adam), watch a held-out scenario set, then validate PER's "
            "baseline and the tuned controller with the exact qpsolvers allocator. Writes "
            "tune.toml, checkpoint.json (after every step), summary.json, result.json and "
            "PNG reports into --out. With no JOB file the default PER22 job runs "
            "(`tvsjax tune --show-config` prints it)."
        ),
    )
    p.add_argument("job", nargs="?", help="tune job TOML file (default: the PER22 job)")
    p.add_argument("--out", default="runs/tune", help="run directory (default runs/tune)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted job in --out (same job file) to the same result",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit with status 1 unless the tuned controller beats PER's baseline on the "
        "held-out set under the exact allocator",
    )
    p.add_argument(
        "--no-validate",
        action="store_true",
        help="skip the exact-allocator validation (the verdict then uses the differentiable one)",
    )
    p.add_argument(
        "--preset",
        choices=("per22", "per22_march", "tvsjax"),
        help="start from this controller preset (sets [controller] preset of the job)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--show-config", action="store_true",
                   help="print the default job (or check and print JOB) and exit")
    p.set_defaults(func=_run)


def _user_error(msg: str):
    from tvsjax._errors import UserError

    return UserError(msg)


def _run(args: argparse.Namespace) -> int:
    from tvsjax import tune

    if args.show_config:
        if args.job:  # the given job, checked, as tvsjax reads it
            tune.load_spec(args.job)
            with open(args.job, encoding="utf-8") as fh:
                sys.stdout.write(f"# {args.job}: a valid tune job\n" + fh.read())
        else:
            sys.stdout.write(tune.DEFAULT_TOML)
        return 0
    from tvsjax import config as _config

    if args.preset:
        import tomllib

        doc = _config.load_document(args.job) if args.job else tomllib.loads(tune.DEFAULT_TOML)
        doc.setdefault("controller", {})["preset"] = args.preset
        spec = tune.parse_spec(doc, source=args.job or "default tune job")
    else:
        spec = tune.load_spec(args.job) if args.job else tune.default_spec()
    try:
        res = tune.run(
            spec,
            args.out,
            resume=args.resume,
            progress=not args.no_progress,
            validate=not args.no_validate,
        )
    except tune.CheckpointExists as exc:
        raise _user_error(f"{exc}: pass --resume to continue it or choose another --out") from None
    except tune.NothingToResume as exc:
        raise _user_error(f"{exc}; run without --resume to start it") from None
    except KeyboardInterrupt:
        print(
            f"tvsjax tune: interrupted; the last checkpoint is in {args.out}; continue with "
            f"`tvsjax tune {args.job or ''} --out {args.out} --resume`",
            file=sys.stderr,
        )
        return 130
    terms = res.summary.get("heldout_terms", {})
    if terms:
        print("held-out objective terms (baseline -> tuned):")
        for k, v in terms.items():
            print(f"  {k:22s} {v['baseline']:10.4f} -> {v['tuned']:10.4f}")
    knots = res.summary["yaw_limit"]["relative_change"]
    print("yaw limit at PER's knots, relative change: "
          + " ".join(f"{100 * x:+.0f}%" for x in knots))
    verdict = res.summary["verdict"]
    s = res.summary
    t1 = s.get("first_step_seconds")
    first = "" if t1 is None else f", {t1:.0f} s of it the first step, compiling or loading it"
    print(
        f"tuned {', '.join(s['tuned_parameters'])} in {s['steps_run']} steps "
        f"({s['seconds']:.0f} s{first}); best step {s['best_step']}; "
        f"non-finite gradients: {s['nonfinite_gradients']}"
    )
    print(f"results in {args.out}: result.json, summary.json, loss_history.png, spline.png")
    if verdict["passed"]:
        print(verdict["message"])
        return 0
    print(f"WARNING: {verdict['message']}", file=sys.stderr)
    return 1 if args.strict else 0
