"""Test configuration.

Tests run in JAX's default float32. Tests that need float64 (gradient checks, parity against
exact solvers) use the `x64` fixture, which enables it for that test only through
`jax.enable_x64`, so library code never has to touch global state.
"""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (restored afterwards)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compilation caches after each test module, so that one process
    running the whole suite does not keep every module's compiled closed loops alive (the
    default run compiles dozens of large programs; holding all of them grew the process by
    several GiB). Later modules that need a shape again recompile it or load it from the
    persistent compilation cache when the CLI tests enabled it."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()
