"""Argument groups shared by the subcommands, and the mapping of library errors to flags.

Every job that writes a run directory takes the same flags for it (`add_run_dir_args`): `--out`,
and, where the job supports them, `--resume` (continue the job in --out) and `--force` (replace
what is there; only a tvsjax run directory or an empty one is ever replaced). The library
raises `tvsjax.rundir` errors in its own terms; `run_dir_message` turns them into the
message a terminal user needs, naming these flags.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any

from tvsjax._errors import UserError
from tvsjax.rundir import (
    NotARunDir,
    NothingToResume,
    RunDirError,
    RunDirExists,
    RunDirMismatch,
    RunDirNotWritable,
)

__all__ = [
    "add_progress_arg",
    "add_run_dir_args",
    "key_value",
    "mode_of",
    "positive_int",
    "run_dir_message",
    "toml_value",
]


def add_run_dir_args(p: argparse.ArgumentParser, *, out_help: str, required: bool = True,
                     default: Path | None = None, resume: bool = False,
                     force: bool = True) -> None:  # fmt: skip
    """`--out DIR` and, if the job supports them, `--resume` and `--force`."""
    p.add_argument(
        "--out", type=Path, required=required and default is None, default=default,
        metavar="DIR", help=out_help,
    )  # fmt: skip
    if resume:
        p.add_argument(
            "--resume", action="store_true",
            help="continue the interrupted job in --out (the same job file) to the same result",
        )  # fmt: skip
    if force:
        p.add_argument(
            "--force", action="store_true",
            help="replace the --out directory as a whole if it exists",
        )  # fmt: skip


def add_progress_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def mode_of(args: argparse.Namespace) -> str:
    """The `tvsjax.rundir` mode the flags ask for ("new", "resume" or "force")."""
    resume = bool(getattr(args, "resume", False))
    force = bool(getattr(args, "force", False))
    if resume and force:
        raise UserError("--resume and --force exclude each other: continue the run or replace it")
    return "resume" if resume else "force" if force else "new"


def run_dir_message(exc: RunDirError, args: argparse.Namespace) -> str:
    """The terminal message for a run-directory error, naming the flags of this command."""
    has_resume = hasattr(args, "resume")
    has_force = hasattr(args, "force")
    base = f"--out {exc}"
    if isinstance(exc, RunDirExists):
        ways = []
        if exc.resumable and has_resume:
            ways.append("pass --resume to continue it")
        if has_force:
            ways.append("pass --force to replace it")
        ways.append("choose another --out")
        return f"{base}; " + ", or ".join(ways)
    if isinstance(exc, NothingToResume):
        return f"{base}; start it without --resume"
    if isinstance(exc, RunDirMismatch):
        return f"{base} (with --resume)"
    if isinstance(exc, (NotARunDir, RunDirNotWritable)):
        return base
    return str(exc)


def toml_value(text: str) -> Any:
    """A command-line value in TOML syntax (`12`, `[6, 9]`, `true`); anything else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def key_value(item: str, flag: str) -> tuple[str, Any]:
    """`KEY=VALUE` of a repeatable flag, the value in TOML syntax."""
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise UserError(f"{flag} {item!r}: expected KEY=VALUE")
    return key, toml_value(value.strip())


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v
