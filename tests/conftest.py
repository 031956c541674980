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
