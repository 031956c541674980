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

from tvsjax._host import usable_cores  # noqa: E402
from tvsjax._progress import CACHE_ENV, cache_switched_off, enable_compilation_cache  # noqa: E402
from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults  # noqa: E402

# The CLI's XLA code-generation defaults (`tvsjax.cli.xla.XLA_CPU_DEFAULTS`), so that the suite
# compiles with the CLI's XLA settings (but for the optimisation level below); set before the
# first computation of the session and inherited by subprocesses. TVSJAX_XLA_CPU_DEFAULTS=0
# runs the suite with XLA's own defaults.
apply_xla_cpu_defaults()

# Two CPU devices in every test process (and, inherited, in the CLI subprocesses), as the CLI
# makes on a 2-core machine (`tvsjax.cli.xla.apply_cpu_devices`): batched simulations and
# tuning minibatches of even size are then split over two devices (`tvsjax.devices`), so the
# suite runs the sharded programs users run. Fixed at 2, not one per core, so the suite
# computes the same on every machine. TVSJAX_TEST_CPU_DEVICES=1 runs it on one device (the
# count is also handed to the CLI subprocesses through TVSJAX_CPU_DEVICES).
os.environ["TVSJAX_CPU_DEVICES"] = os.environ.get("TVSJAX_TEST_CPU_DEVICES", "2")
apply_cpu_devices(int(os.environ["TVSJAX_CPU_DEVICES"]))

# Test session only (never the CLI): LLVM optimisation level 0 in XLA's CPU backend. The suite's
# time is mostly compilation (docs/timings.md), and level 0 skips LLVM's optimisation passes.
# Measured on the 2-core development VM, whole default suite one run after the other: level 3
# (XLA's default) 903 s wall / 1703 s CPU, level 0 598 s / 1104 s; 602 passed at both. The
# machine code is slower (the suite's shapes are small) and may round differently at the ulp
# level (seen: tests/test_standstill_gradients.py's step map one float32 ulp apart), so every
# tolerance here must hold at either level; that file's central difference did not (one ulp
# was 1.6 % of its quotient) and was fixed. Inherited by subprocesses.
# TVSJAX_TEST_XLA_OPT_LEVEL=3 runs the suite with the CLI's machine code.
_OPT = "--xla_backend_optimization_level"
if _OPT not in os.environ.get("XLA_FLAGS", ""):
    _level = os.environ.get("TVSJAX_TEST_XLA_OPT_LEVEL", "0")
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_OPT}={_level}".strip()

# One persistent compilation cache per test process, in a fresh temporary directory (never the
# user's ~/.cache: a run is hermetic, and its timing does not depend on what an earlier run left
# there), switched on before the first test, and inherited through the environment by the CLI
# (in-process and subprocess) and by the experiment scripts. A program compiled again later in
# the process -- after `_release_compiled_programs` below, by a new `jit` wrapper of the same
# function, or in a subprocess -- is then loaded instead of compiled. Each pytest-xdist worker
# makes its own (it inherits the controller's variables, `_OWNED` tells it the directory is not
# the caller's): JAX writes cache entries in place, so a worker could read another's half-written
# entry. TVSJAX_COMPILATION_CACHE set by the caller wins ("0" switches the cache off; a
# directory gets one subdirectory per worker).
_OWNED = "TVSJAX_TEST_OWN_CACHE"
_OWN_CACHE = None
if CACHE_ENV not in os.environ or os.environ.get(_OWNED) == os.environ[CACHE_ENV]:
    _OWN_CACHE = tempfile.mkdtemp(prefix="tvsjax-test-jax-cache-")
    os.environ[CACHE_ENV] = os.environ[_OWNED] = _OWN_CACHE
elif os.environ.get("PYTEST_XDIST_WORKER") and not cache_switched_off(os.environ[CACHE_ENV]):
    # the caller's directory: one subdirectory per worker (gw0, gw1, ...), kept between runs
    os.environ[CACHE_ENV] = os.path.join(os.environ[CACHE_ENV], os.environ["PYTEST_XDIST_WORKER"])
enable_compilation_cache()

MAX_WORKERS = 4
"""Most pytest-xdist workers `-n auto` starts (pyproject addopts): XLA compiles on about one
core, so the suite scales with cores, but each worker peaks at ~3.5 GiB."""


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook; absent with -p no:xdist
def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core this process may use, at most `MAX_WORKERS`."""
    return min(MAX_WORKERS, usable_cores())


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
    persistent compilation cache (above) when it took over a second to compile, and the lowered
    programs of the program cache (`tvsjax._programs`, in that directory) from disk."""
    yield
    import gc

    from tvsjax import _programs

    jax.clear_caches()
    _programs.clear_memo()
    gc.collect()


SAME_WORKER = {
    "test_report.py": "test_cli_simulate.py",  # the simulate runs' shapes (2 scenarios, 2 s)
    "test_experiments.py": "test_cli_simulate.py",
    "test_fuzz.py": "test_standstill.py",  # the closed loop at 8 scenarios x 3 s
    "test_validity.py": "test_standstill.py",
}
"""Test modules built to reuse another module's compiled programs (their docstrings say
which), run by the same pytest-xdist worker as that module, whose compilation cache has them."""

LONGEST_FIRST = (
    "test_tune.py", "test_bench_smoke.py", "test_simulate.py", "test_sweep.py",
    "test_cli_simulate.py", "test_dynamics.py", "test_standstill.py", "test_allocator.py",
    "test_slipmin_mode.py", "test_controller.py", "test_standstill_gradients.py",
)  # fmt: skip
"""Test modules (or `SAME_WORKER` groups, by their first module) that take longest (mostly
compilation; docs/timings.md), in that order; the others follow in collection order.
pytest-xdist hands the files to the workers in collection order, one at a time as they finish,
so the longest ones must start first, or one of them starting last keeps a worker busy after
the other has finished."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def key(item):
        name = item.path.name
        return rank.get(SAME_WORKER.get(name, name), len(rank))

    items.sort(key=key)  # stable: a module's tests keep their order, the rest theirs


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook; absent with -p no:xdist
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` (pyproject addopts) with the `SAME_WORKER` groups as one unit."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class _Scheduling(LoadFileScheduling):
        def _split_scope(self, nodeid):
            path = super()._split_scope(nodeid)
            head, _, name = path.rpartition("/")
            lead = SAME_WORKER.get(name)
            return f"{head}/{lead}" if lead else path

    return _Scheduling(config, log)
