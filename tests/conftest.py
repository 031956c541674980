"""Test configuration.

Tests run in JAX's default float32. Tests that need float64 (gradient checks, parity against
exact solvers) use the `x64` fixture, which enables it for that test only through
`jax.enable_x64`, so library code never has to touch global state.
"""

from __future__ import annotations

import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import pytest  # noqa: E402

from tvsjax._progress import CACHE_ENV, enable_compilation_cache  # noqa: E402
from tvsjax.cli.xla import apply_xla_cpu_defaults  # noqa: E402

# The CLI's XLA code-generation defaults (`tvsjax.cli.xla.XLA_CPU_DEFAULTS`), so that the suite
# compiles and runs what the CLI runs; set before the first computation of the session and
# inherited by subprocesses. TVSJAX_XLA_CPU_DEFAULTS=0 runs the suite with XLA's own defaults.
apply_xla_cpu_defaults()

# One persistent compilation cache per test process, in a fresh temporary directory (never the
# user's ~/.cache: a run is hermetic, and its timing does not depend on what an earlier run left
# there), switched on before the first test, and inherited through the environment by the CLI
# (in-process and subprocess) and by the experiment scripts. A program compiled again later in
# the process -- after `_release_compiled_programs` below, by a new `jit` wrapper of the same
# function, or in a subprocess -- is then loaded instead of compiled. Each pytest-xdist worker
# makes its own (it inherits the controller's variables, `_OWNED` tells it the directory is not
# the caller's): JAX writes cache entries in place, so a worker could read another's half-written
# entry. TVSJAX_COMPILATION_CACHE set by the caller wins ("0" switches the cache off).
_OWNED = "TVSJAX_TEST_OWN_CACHE"
_OWN_CACHE = None
if CACHE_ENV not in os.environ or os.environ.get(_OWNED) == os.environ[CACHE_ENV]:
    _OWN_CACHE = tempfile.mkdtemp(prefix="tvsjax-test-jax-cache-")
    os.environ[CACHE_ENV] = os.environ[_OWNED] = _OWN_CACHE
enable_compilation_cache()

MAX_WORKERS = 4
"""Most pytest-xdist workers `-n auto` starts (pyproject addopts): XLA compiles on about one
core, so the suite scales with cores, but each worker peaks at ~3.5 GiB."""


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core this process may use, at most `MAX_WORKERS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(MAX_WORKERS, cores or 1))


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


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
    several GiB). Later modules that need a program again load it from the session's
    persistent compilation cache (above) when it took over a second to compile."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()


LONGEST_FIRST = (
    "test_tune.py", "test_bench_smoke.py", "test_simulate.py", "test_sweep.py",
    "test_dynamics.py", "test_allocator.py", "test_fuzz.py", "test_slipmin_mode.py",
    "test_report.py", "test_experiments.py", "test_cli_simulate.py", "test_controller.py",
    "test_standstill.py", "test_standstill_gradients.py",
)  # fmt: skip
"""Test modules that take longest (compilation, measured by module in docs/timings.md), in
that order; the others follow in collection order. pytest-xdist hands whole files to the
workers in collection order, one at a time as they finish, so the longest ones must start
first, or one of them starting last keeps a worker busy after the other has finished."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps the rest
