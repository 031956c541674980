"""Facts about the host this process runs on, for the parts that size their parallelism by it
(`cli.xla.cpu_device_count`, `sweep.runner.compile_all`, the test session's worker count).
No JAX import: the entry points ask before JAX's backend starts."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The CPU cores this process may run on: its affinity mask (`os.sched_getaffinity`, which
    `taskset` and container CPU sets narrow), else `os.cpu_count()` where the platform has no
    affinity call (not Linux); at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)
