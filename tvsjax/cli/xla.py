"""XLA's CPU settings of the application entry points (the `tvsjax` command and the test
session): `apply_xla_cpu_defaults` (code generation) and `apply_cpu_devices` (one CPU device per
core) edit the `XLA_FLAGS` environment variable, so they live here, at the entry point, and the
library never calls them."""

from __future__ import annotations

import os

from tvsjax._host import usable_cores

XLA_ENV = "TVSJAX_XLA_CPU_DEFAULTS"
"""Environment variable: "0"/"off" leaves XLA's CPU code generation at its defaults
(`apply_xla_cpu_defaults`)."""

XLA_CPU_DEFAULTS = ("--xla_cpu_use_fusion_emitters=false",)
"""XLA flags the entry points add, with jaxlib 0.10 (where they were measured; other versions
get none, since XLA aborts the process on a flag it does not know); they affect only the CPU
backend. The fused elementwise loops of the closed loop are emitted by XLA's classic LLVM
emitter instead of the newer MLIR fusion emitters: measured on the 2-core development CPU
(docs/timings.md) about a third less compile time for the tuning gradient and no slower at run
time."""


def apply_xla_cpu_defaults() -> tuple[str, ...]:
    """Add `XLA_CPU_DEFAULTS` to the `XLA_FLAGS` environment variable (application entry points
    only, before JAX's first computation: XLA reads the variable once, when the backend starts).
    Skipped when `XLA_ENV` is "0"/"off", when jaxlib is not 0.10.x, or for a flag the caller
    already set in `XLA_FLAGS`. Returns the flags added."""
    env = os.environ.get(XLA_ENV, "")
    if env.strip().lower() in ("0", "off", "false", "no"):
        return ()
    try:
        import jaxlib

        version = tuple(int(x) for x in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError):
        return ()
    if version != (0, 10):
        return ()
    current = os.environ.get("XLA_FLAGS", "")
    added = tuple(f for f in XLA_CPU_DEFAULTS if f.split("=")[0] not in current)
    if added:
        os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added


CPU_DEVICES_ENV = "TVSJAX_CPU_DEVICES"
"""Environment variable: how many CPU devices the entry points create (a positive integer;
default one per usable core, at most `MAX_CPU_DEVICES`; "1" = XLA's single CPU device)."""

MAX_CPU_DEVICES = 16
_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def cpu_device_count() -> int:
    """The CPU device count `apply_cpu_devices` asks for: `CPU_DEVICES_ENV` if set, else the
    cores this process may run on (`tvsjax._host.usable_cores`), at most `MAX_CPU_DEVICES`.
    Raises ValueError for a value that is not a positive integer."""
    raw = os.environ.get(CPU_DEVICES_ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"{CPU_DEVICES_ENV} must be a positive integer, got {raw!r}")
        return n
    return min(usable_cores(), MAX_CPU_DEVICES)


def apply_cpu_devices(n: int | None = None) -> int:
    """Ask XLA for `n` CPU devices (default `cpu_device_count()`) by adding
    `--xla_force_host_platform_device_count` to `XLA_FLAGS` (entry points only, before JAX's
    first computation; a count the caller already put in `XLA_FLAGS` wins). Batches are then
    split over the devices (`tvsjax.devices`): one XLA CPU program gets little from a second
    core, so this is how a batch uses every core (docs/timings.md, sessions 9 and 32). GPUs
    are unaffected.
    Returns the count in effect (the caller's, if they set one; 1 if unknown)."""
    n = cpu_device_count() if n is None else int(n)  # a bad TVSJAX_CPU_DEVICES is refused
    current = os.environ.get("XLA_FLAGS", "")
    for part in current.split():
        if part.startswith(_DEVICE_FLAG + "="):
            try:
                return int(part.split("=", 1)[1])
            except ValueError:
                return 1
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{current} {_DEVICE_FLAG}={n}".strip()
    return n
