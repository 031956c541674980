"""Exceptions of the tuner that the CLI maps to its flags (the library speaks in run
directories and TOML keys; `tvsjax._cli_tune` names `--resume` / `--out`)."""

from __future__ import annotations

from tvsjax._errors import UserError


class CheckpointExists(UserError):
    """The run directory already holds a tuning checkpoint and resuming was not asked for."""

    def __init__(self, out_dir: str):
        super().__init__(f"{out_dir}: holds a tuning checkpoint; resume it or choose another "
                         "run directory")
        self.out_dir = out_dir


class NothingToResume(UserError):
    """Resuming was asked for, but the run directory holds no checkpoint."""

    def __init__(self, out_dir: str):
        super().__init__(f"{out_dir}: nothing to resume (no checkpoint.json)")
        self.out_dir = out_dir


class Interrupted(Exception):
    """`run` stopped (after `max_steps` in this call) before the job finished; resume it."""

    def __init__(self, step: int):
        super().__init__(f"stopped after step {step}; resume the run directory to continue")
        self.step = step
