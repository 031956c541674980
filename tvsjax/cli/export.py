"""`tvsjax export`: a finished tuning run into the controller's own configuration formats.

    tvsjax export RUN_DIR --format matlab|c|json|toml|mat|all [--out FILE_OR_DIR] [--strict]
                  [--float] [--plain] [--force]
    tvsjax export RUN_DIR --diff startup.m [--show-unchanged]   what the tuned values change

Reads `RUN_DIR/result.json` (written by `tvsjax tune` when the job has finished) and writes,
by default into `RUN_DIR/export/`: `startup_tvsjax.m` (MATLAB, PER's startup.m names and form),
`tvs_params.h` (C header), `tvs_params.json`, `tvs_params.toml` (`all`: these four), and
`tvs_params.mat` (`--format mat`). Everything is checked and rendered before anything is
written; each file is written atomically; existing files are replaced only with `--force`.
`--diff` reads the team's startup.m (what it cannot read is listed, not fatal) and prints
every value the tuned controller changes. See `tvsjax.export`.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    from tvsjax.export import BINARY_FILENAMES, DEFAULT_FILENAMES, FORMATS

    names = ", ".join(f"{f}: {n}" for f, n in {**DEFAULT_FILENAMES, **BINARY_FILENAMES}.items())
    p = subparsers.add_parser(
        "export",
        help="export a tuned controller to MATLAB (startup.m style), C, JSON, TOML or .mat",
        description="Export the tuned controller of a finished 'tvsjax tune' run in the "
        "controller's own configuration: a MATLAB parameter script in the style of PER's "
        "startup.m (same names, gains as plain assignments, the rest as Simulink.Parameter), "
        "a C header of static const doubles (or floats), JSON/TOML, and a .mat file. Every "
        "file carries the run's provenance (package version, git commit, config hash, date, "
        f"objectives, validation verdict). Default files in RUN_DIR/export/: {names}. "
        "--diff compares the tuned values with a team's startup.m.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a finished tvsjax tune run")
    p.add_argument(
        "--format",
        choices=(*FORMATS, "mat", "all"),
        help="output format ('all': matlab, c, json and toml); required unless --diff",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output file (one format; an existing directory gets the default name) or "
        "directory (--format all); default RUN_DIR/export/",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="refuse to export a run whose validation verdict did not pass",
    )
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.add_argument(
        "--float",
        action="store_true",
        help="C header in float (static const float, f literals, TVS_<name>_LEN array "
        "lengths) instead of double",
    )
    p.add_argument(
        "--plain",
        action="store_true",
        help="MATLAB script of plain double assignments (no Simulink.Parameter objects)",
    )
    p.add_argument(
        "--diff",
        type=Path,
        metavar="STARTUP_M",
        help="print what the tuned values change in this MATLAB script (a team's startup.m); "
        "statements it cannot read are listed and skipped",
    )
    p.add_argument(
        "--show-unchanged", action="store_true", help="with --diff: list unchanged values too"
    )
    p.set_defaults(func=_export)


def _export(args) -> int:
    from tvsjax import export
    from tvsjax._errors import UserError

    if args.format is None and args.diff is None:
        raise UserError("give --format FORMAT (or --diff STARTUP_M to compare only)")
    if args.float and args.format not in ("c", "all"):
        raise UserError(f"--float is for the C header: use it with --format c or all, not "
                        f"--format {args.format}")  # fmt: skip
    if args.plain and args.format not in ("matlab", "all"):
        raise UserError(f"--plain is for the MATLAB script: use it with --format matlab or "
                        f"all, not --format {args.format}")  # fmt: skip
    result = export.load_result(args.run_dir)
    verdict = result["verdict"]
    if args.diff is not None:
        team = export.read_startup(args.diff)
        tuned = export.per_values(export.controller_from_result(result, "controller"))
        rows = export.diff_values(team.values, tuned)
        for line in team.report():
            print(line, file=sys.stderr)
        sys.stdout.write(export.format_diff(rows, old_label=args.diff.name, new_label="tuned",
                                            show_unchanged=args.show_unchanged))  # fmt: skip
    if args.format is not None:
        paths = export.export_run(
            args.run_dir,
            args.format,
            args.out,
            require_passed=args.strict,
            force=args.force,
            c_type="float" if args.float else "double",
            matlab_plain=args.plain,
        )
        for p in paths:
            print(p)
    if verdict.get("passed") is not True:
        print(
            f"tvsjax export: warning: the run's validation verdict did not pass "
            f"({verdict.get('message', 'no message')}); the files say so in their provenance",
            file=sys.stderr,
        )
    return 0
