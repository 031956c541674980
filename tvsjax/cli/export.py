"""`tvsjax export`: a finished tuning run into the controller's own configuration formats.

    tvsjax export RUN_DIR --format matlab|c|json|toml|all [--out FILE_OR_DIR] [--strict]

Reads `RUN_DIR/result.json` (written by `tvsjax tune` when the job has finished) and writes,
by default into `RUN_DIR/export/`: `startup_tvsjax.m` (MATLAB, PER's startup.m names and form),
`tvs_params.h` (C header), `tvs_params.json`, `tvs_params.toml`. Everything is checked and
rendered before anything is written; each file is written atomically. See `tvsjax.export`.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    from tvsjax.export import DEFAULT_FILENAMES, FORMATS

    names = ", ".join(f"{f}: {n}" for f, n in DEFAULT_FILENAMES.items())
    p = subparsers.add_parser(
        "export",
        help="export a tuned controller to MATLAB (startup.m style), C, JSON or TOML",
        description="Export the tuned controller of a finished 'tvsjax tune' run in the "
        "controller's own configuration: a MATLAB parameter script in the style of PER's "
        "startup.m (same names, gains as plain assignments, the rest as Simulink.Parameter), "
        "a C header of static const doubles, and JSON/TOML. Every file carries the run's "
        "provenance (package version, git commit, config hash, date, objectives, validation "
        f"verdict). Default files in RUN_DIR/export/: {names}.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a finished tvsjax tune run")
    p.add_argument(
        "--format",
        required=True,
        choices=(*FORMATS, "all"),
        help="output format ('all': the four formats)",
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
    p.set_defaults(func=_export)


def _export(args) -> int:
    from tvsjax import export

    result = export.load_result(args.run_dir)
    verdict = result["verdict"]
    paths = export.export_run(args.run_dir, args.format, args.out, require_passed=args.strict)
    if verdict.get("passed") is not True:
        print(
            f"tvsjax export: warning: the run's validation verdict did not pass "
            f"({verdict.get('message', 'no message')}); the files say so in their provenance",
            file=sys.stderr,
        )
    for p in paths:
        print(p)
    return 0
