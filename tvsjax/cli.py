"""The `tvsjax` command.

Each job lives in its own module and registers its subcommand here (`register(subparsers)`
sets `func` on its parser). User mistakes raise `tvsjax.UserError`; `main` prints the message
and exits with status 2, without a traceback.

float64: JAX enables it only globally, so the library never does. Subcommands that need it
accept `--x64`, which `main` applies here, at the application entry point.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from tvsjax._errors import UserError

# (module, attribute) of each subcommand's `register` function, in --help order.
_SUBCOMMANDS: tuple[str, ...] = (
    "tvsjax._cli_tire",
    "tvsjax._cli_simulate",
    "tvsjax._cli_tune",
    "tvsjax._cli_export",
    "tvsjax._cli_sweep",
    "tvsjax._cli_report",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tvsjax",
        description=(
            "Differentiable, batched simulator and tuner for the PER22 torque vectoring "
            "controller. Every command writes its results into a run directory."
        ),
    )
    from tvsjax._version import __version__

    parser.add_argument("--version", action="version", version=f"tvsjax {__version__}")
    parser.add_argument(
        "--x64",
        action="store_true",
        help="run JAX in float64 (slower; default float32). Applies to the whole command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for modname in _SUBCOMMANDS:
        importlib.import_module(modname).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    try:
        rc = args.func(args)
    except UserError as exc:
        print(f"tvsjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tvsjax {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
