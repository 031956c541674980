"""`tvsjax report RUN_DIR`: an HTML page and a Markdown file of a simulate, tune or sweep run.

    tvsjax report RUN_DIR [--out DIR] [--force] [--no-authority] [--max-runs N]

Writes `report.html` (self-contained: figures embedded), `report.md` with `figures/*.png`, and
`report.json` (the tables) into `RUN_DIR/report/` by default. See `tvsjax.app.report`.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="an HTML + Markdown report of a simulate, tune, sweep or sensitivity run directory",
        description="Read a run directory written by 'tvsjax simulate', 'tvsjax tune', "
        "'tvsjax sweep' or 'tvsjax sensitivity' and write one self-contained HTML page "
        "(figures embedded) and a Markdown file: KPI tables with units and deltas (TV vs "
        "no TV, tuned vs baseline), the status legend, the figures, provenance. Default "
        "output: RUN_DIR/report/.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a tvsjax run directory")
    p.add_argument("--out", type=Path, default=None, help="output directory (default "
                   "RUN_DIR/report)")  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace an existing report")
    p.add_argument(
        "--no-authority",
        action="store_true",
        help="skip the yaw-moment authority diagram of a simulate run (it compiles one "
        "batched allocator call, tens of seconds on a laptop)",
    )
    p.add_argument("--max-runs", type=int, default=20, metavar="N",
                   help="per-scenario figures for the first N scenarios (default 20)")  # fmt: skip
    p.set_defaults(func=_report)


def _report(args) -> int:
    from tvsjax._errors import UserError
    from tvsjax.app import report

    if args.max_runs < 0:
        raise UserError(f"--max-runs must be >= 0, got {args.max_runs}")
    kind = report.detect(args.run_dir)
    print(f"report of a '{kind}' run: {args.run_dir}", file=sys.stderr)
    paths = report.write_report(
        args.run_dir,
        args.out,
        force=args.force,
        authority=not args.no_authority,
        max_runs=args.max_runs,
    )
    for p in paths:
        print(p)
    return 0
