"""`tvsjax simulate`: closed-loop runs from a TOML job into a run directory.

    tvsjax simulate [JOB.toml] --out DIR [--compare-baseline] [--chunk N] [--force]
    tvsjax simulate --manoeuvre step_steer --speed 12 --arg steer_deg=30 --out DIR

Parses the flags into a job document, validates it (`tvsjax.config`), opens the run directory
before simulating (`tvsjax.app.simulate_run`: an existing non-empty --out is refused unless
--force, an unwritable one fails at once), runs it (`tvsjax.batch.run_job`) and prints the
console table. The run directory's contents are described in `tvsjax.app.simulate_run`.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

from tvsjax._errors import UserError
from tvsjax.cli.args import add_progress_arg, add_run_dir_args, key_value


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="closed-loop simulation of the PER22 car and TV controller on manoeuvres",
        description="Simulate a batch of manoeuvres (a TOML job; without one, the default "
        "PER22 batch: constant-velocity turns at 9, 15 and 21 m/s, step steer, skidpad, "
        "acceleration and braking) in one compiled, vectorised call per chunk, and write a "
        "run directory with the resolved config, summary.json (KPIs and statuses), CSV time "
        "series and PNG figures. Write a job to edit with 'tvsjax config show --out job.toml'.",
    )
    p.add_argument("config", nargs="?", type=Path, help="TOML job file (default: PER22 batch)")
    add_run_dir_args(p, out_help="run directory to create", force=True)
    p.add_argument(
        "--compare-baseline",
        action="store_true",
        help="also run every scenario without torque vectoring (pedal torque split equally, "
        "same limits) and put both in the summary and figures",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=None,
        metavar="N",
        help="simulate N scenarios per compiled call (the last chunk is padded, so it "
        "compiles once); default: the whole batch in one call",
    )
    p.add_argument(
        "--manoeuvre",
        metavar="KIND",
        help="quick run: replace the job's scenarios by one manoeuvre of this kind "
        "(a key of tvsjax.manoeuvres.BUILDERS), with --speed and --arg",
    )
    p.add_argument("--speed", type=float, help="quick run: the manoeuvre's speed [m/s]")
    p.add_argument(
        "--arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="quick run: a builder argument of --manoeuvre (VALUE in TOML syntax; a list "
        "like [6, 9] makes one run per value); repeatable",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a job value, e.g. car.mass=310, controller.p_gain=20, "
        "simulation.delay=0.022, scenario.duration=5 (every scenario); repeatable",
    )
    p.add_argument(
        "--max-figures",
        type=int,
        default=20,
        metavar="N",
        help="write figures for the first N runs only (default 20; 0: none)",
    )
    p.add_argument("--no-timeseries", action="store_true", help="do not write the CSV files")
    add_progress_arg(p)
    p.set_defaults(func=_simulate)


# --- the job from the command line -------------------------------------------------------------


def job_document(args) -> tuple[dict[str, Any], str]:
    """The job document from the positional config (or the default) and the quick-run
    options; returns (document, source name for messages)."""
    from tvsjax import config as _cfg

    if args.config is not None:
        doc, source = _cfg.load_document(args.config), str(args.config)
    else:
        doc, source = _cfg.default_document(), "default config"
    if args.manoeuvre is None:
        if args.speed is not None or args.arg:
            raise UserError("--speed and --arg need --manoeuvre KIND")
    else:
        table: dict[str, Any] = {"kind": args.manoeuvre}
        if args.speed is not None:
            table["speed"] = args.speed
        for item in args.arg:
            k, v = key_value(item, "--arg")
            table[k] = v
        doc["scenario"] = [table]
        source += f" with --manoeuvre {args.manoeuvre}"
    for item in args.set:
        k, v = key_value(item, "--set")
        section, dot, name = k.partition(".")
        if not dot or not name:
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        if section == "scenario":
            tables = doc.get("scenario")
            if not isinstance(tables, list):
                raise UserError(f"--set {item!r}: the job has no [[scenario]] tables")
            for t in tables:
                if isinstance(t, dict):
                    t[name] = v
        elif section in ("simulation", "car", "controller", "driver"):
            table = doc.setdefault(section, {})
            if not isinstance(table, dict):
                raise UserError(f"--set {item!r}: [{section}] is not a table in {source}")
            if section != "simulation":
                table = _cfg.flatten(table)
                doc[section] = table
            table[name] = v
        else:
            raise UserError(
                f"--set {item!r}: unknown section {section!r}; allowed: simulation, car, "
                "controller, driver, scenario"
            )
    if args.set:
        source += " with --set"
    return doc, source


# --- the command ---------------------------------------------------------------------------------


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _simulate(args) -> int:
    from tvsjax import config as _cfg
    from tvsjax.app import simulate_run
    from tvsjax.batch import BASELINE, run_job

    if args.chunk is not None and args.chunk < 1:
        raise UserError(f"--chunk must be >= 1, got {args.chunk}")
    if args.max_figures < 0:
        raise UserError(f"--max-figures must be >= 0, got {args.max_figures}")
    doc, source = job_document(args)
    cfg = _cfg.parse_config(doc, source)
    if args.compare_baseline and cfg.simulation.allocation == BASELINE:
        raise UserError(
            "--compare-baseline: the job's simulation.allocation is already 'equal' (the "
            "no-TV baseline); set it to 'differentiable' or 'exact'"
        )
    rd = simulate_run.open_run_dir(args.out, cfg, force=args.force)
    progress = not args.no_progress
    print(
        f"{len(cfg.runs)} run(s), {cfg.simulation.duration:g} s, allocation "
        f"{cfg.simulation.allocation}" + (" + equal (baseline)" if args.compare_baseline else ""),
        file=sys.stderr,
    )
    try:
        run = run_job(cfg, compare_baseline=args.compare_baseline, chunk=args.chunk,
                      progress=progress)  # fmt: skip
    except BaseException:
        rd.discard()
        raise
    command = shlex.join(["tvsjax", "simulate", *_argv_tail(args)])
    summary = simulate_run.write_run_dir(rd, cfg, run, max_figures=args.max_figures,
                                         timeseries=not args.no_timeseries, progress=progress,
                                         command=command)  # fmt: skip
    from tvsjax.kpis import KPI_UNITS

    cols = ("yaw_rms", "ay_steady", "beta_peak", "exit_speed", "energy")
    w = max(12, *(len(e["name"]) for e in summary["runs"]))
    heads = [f"{c} [{KPI_UNITS[c]}]" for c in cols]
    cw = [max(10, len(h)) for h in heads]
    print(f"{'run':{w}s} {'status':18s} " + " ".join(f"{h:>{n}s}" for h, n in zip(heads, cw,
                                                                                 strict=True)))
    for e in summary["runs"]:
        for label, block in [("", e)] + ([("  no TV", e["baseline"])] if "baseline" in e else []):
            vals = " ".join(
                f"{_fmt(block['kpis'][c]['value'] if block['kpis'][c]['applies'] else None):>{n}s}"
                for c, n in zip(cols, cw, strict=True)
            )
            flags = ",".join(block["status"]["flags"])
            print(f"{label or e['name']:{w}s} {flags:18s} {vals}")
    print("(- : does not apply to the manoeuvre or not finite; statuses: tvsjax report RUN_DIR "
          "explains every flag)")
    print(f"wrote {args.out} ({summary['n_runs']} runs; summary.json, config.toml)")
    return 0


def _argv_tail(args) -> list[str]:
    out = [] if args.config is None else [str(args.config)]
    out += ["--out", str(args.out)]
    if args.compare_baseline:
        out.append("--compare-baseline")
    if args.chunk is not None:
        out += ["--chunk", str(args.chunk)]
    if args.manoeuvre:
        out += ["--manoeuvre", args.manoeuvre]
    if args.speed is not None:
        out += ["--speed", f"{args.speed:g}"]
    for a in args.arg:
        out += ["--arg", a]
    for s in args.set:
        out += ["--set", s]
    return out
