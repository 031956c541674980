"""XLA's CPU code-generation defaults of the application entry points (the `tvsjax` command
and the test session): `apply_xla_cpu_defaults` edits the `XLA_FLAGS` environment variable, so
it lives here, at the entry point, and the library never calls it."""

from __future__ import annotations

import os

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
