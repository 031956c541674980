"""Small helpers for telling the user what the package is doing while JAX compiles.

`compiling(what, batch)` prints one line to stderr, e.g.
``compiling closed-loop simulation for batch 1024 (first call; cached afterwards)…``, before the
first call of a compiled program, so a long first step is not silent. `enable_compilation_cache`
switches on JAX's persistent compilation cache (application entry points only; the CLI does
this by default; XLA's code-generation defaults are the CLI's, `tvsjax.cli.xla`).
"""

from __future__ import annotations

import os
import sys

CACHE_ENV = "TVSJAX_COMPILATION_CACHE"
"""Environment variable: a directory for the persistent compilation cache, or "0"/"off" to
switch it off (default: `default_cache_dir()`)."""


def cache_switched_off(value: str) -> bool:
    """Whether a `CACHE_ENV` value switches the cache off: "", "0", "off", "false", "no"."""
    return value.strip().lower() in ("", "0", "off", "false", "no")


def compiling(what: str, batch: int | None = None, *, stream=None, enabled: bool = True) -> None:
    """Print "compiling <what> for batch <n>…" to `stream` (stderr by default)."""
    if not enabled:
        return
    shape = f" for batch {batch}" if batch is not None else ""
    print(f"compiling {what}{shape}…", file=stream or sys.stderr, flush=True)


def default_cache_dir() -> str:
    """The user cache directory for compiled programs: `$XDG_CACHE_HOME/tvsjax/jax`
    (`~/.cache/tvsjax/jax` when XDG_CACHE_HOME is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "tvsjax", "jax")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Switch on JAX's persistent compilation cache in `path` (default: the `CACHE_ENV`
    variable, else `default_cache_dir()`); "0", "off", "false" or "" in the variable switch it
    off. Returns the directory used, or None when off. Application entry points only (it sets
    JAX's global configuration); programs compiling in under a second are not cached. Also
    enables the program cache (`tvsjax._programs`: lowered programs, so a warm start skips
    tracing too) in `<path>/tvsjax-programs`, unless `TVSJAX_PROGRAM_CACHE` is "0"/"off"."""
    if path is None:
        env = os.environ.get(CACHE_ENV)
        if env is not None and cache_switched_off(env):
            return None
        path = env or default_cache_dir()
    import jax

    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from tvsjax import _programs

    if not cache_switched_off(os.environ.get(_programs.PROGRAM_CACHE_ENV, "on")):
        _programs.enable(os.path.join(path, _programs.SUBDIR))
    return path
