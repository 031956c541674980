"""`tvsjax config`: write out or check a simulation job (TOML).

    tvsjax config show [--out FILE] [--resolved]      the default job as TOML
    tvsjax config check JOB.toml                      validate a job, list its runs
"""

from __future__ import annotations

import sys
from pathlib import Path

from tvsjax._errors import UserError


def register(subparsers) -> None:
    c = subparsers.add_parser(
        "config",
        help="write out or check a simulation job (TOML)",
        description="Print or write the default simulation job (commented TOML), or validate "
        "a job file without running it.",
    )
    sub = c.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    sub.required = True
    s = sub.add_parser(
        "show",
        help="print (or write) the default PER22 simulation job",
        description="The default job as commented TOML, to edit and pass to 'tvsjax "
        "simulate'. --resolved prints the fully expanded form that run directories store.",
    )
    s.add_argument("--out", type=Path, help="write to this file instead of printing")
    s.add_argument("--resolved", action="store_true", help="expanded form, no comments")
    s.set_defaults(func=_config_show)
    k = sub.add_parser(
        "check",
        help="validate a simulation job and list its runs",
        description="Parse and validate a job (every key, range and manoeuvre) without "
        "simulating; exits 2 with a message naming the bad key.",
    )
    k.add_argument("config", type=Path, help="TOML job file")
    k.set_defaults(func=_config_check)


def _config_show(args) -> int:
    from tvsjax import config as _cfg
    from tvsjax._io import write_text

    text = _cfg.dump_config(_cfg.default_config()) if args.resolved else _cfg.DEFAULT_TOML
    if args.out is None:
        sys.stdout.write(text)
    else:
        if args.out.is_dir():
            raise UserError(f"--out {args.out}: is a directory; give a file name")
        write_text(args.out, text)
        print(f"wrote {args.out}")
    return 0


def _config_check(args) -> int:
    from tvsjax import config as _cfg

    cfg = _cfg.load_config(args.config)
    s = cfg.simulation
    print(f"{args.config}: valid; {len(cfg.runs)} run(s), {s.duration:g} s, {s.allocation}")
    for r in cfg.runs:
        desc = ", ".join(f"{k}={v}" for k, v in r.args.items())
        print(f"  {r.name}: {r.kind}({desc})")
    return 0
