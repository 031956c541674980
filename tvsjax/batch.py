"""Running a simulation job: a validated job's scenarios simulated in chunks of one compiled
shape, with the no-torque-vectoring baseline on request (the study behind `tvsjax simulate`).

`run_job(cfg)` builds the job (`tvsjax.config.build_job`) and returns a `JobResult` with one
`BatchResult` per allocation (the job's, then the `equal` baseline); `run_batch` simulates
stacked scenarios in chunks so that the whole batch compiles once. Results are host NumPy
arrays. Writing them is the application layer's business (`tvsjax.app.simulate_run`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any

import numpy as np

from tvsjax._errors import UserError

__all__ = ["BASELINE", "BatchResult", "JobResult", "run_batch", "run_job"]

BASELINE = "equal"
"""The no-torque-vectoring allocation of a baseline comparison (pedal torque split equally)."""


@dataclasses.dataclass
class BatchResult:
    """Host (NumPy) results of one allocation over the whole batch: `trace` (a `Trace` with a
    leading run axis), `kpis` {name: (N,)}, `status` (N,) int `Status` flags, timings [s]."""

    allocation: str
    trace: Any
    kpis: dict[str, np.ndarray]
    status: np.ndarray
    first_chunk_s: float
    total_s: float
    chunk: int
    n_chunks: int


def run_batch(scenarios, sim_config, n: int, chunk: int | None = None, bar=None) -> BatchResult:
    """Simulate `n` stacked scenarios in chunks of `chunk` (default: all at once); every chunk
    is one `simulate_batch` call of the same shape (the last one padded by repeating the last
    scenario), so the batch compiles once. `bar`: an optional tqdm bar advanced per run."""
    import jax

    from tvsjax.devices import take_rows
    from tvsjax.simulate import simulate_batch

    size = n if chunk is None else max(1, min(chunk, n))
    parts = []
    t0 = time.perf_counter()
    first = None
    n_chunks = 0
    for start in range(0, n, size):
        idx = np.minimum(np.arange(start, start + size), n - 1)
        part = scenarios if size == n else take_rows(scenarios, idx)  # host rows
        res = simulate_batch(part, sim_config)
        host = jax.device_get((res.trace, res.kpis, res.status))
        valid = min(size, n - start)
        parts.append(jax.tree.map(lambda a, valid=valid: np.asarray(a)[:valid], host))
        n_chunks += 1
        if first is None:
            first = time.perf_counter() - t0
        if bar is not None:
            bar.update(valid)
    total = time.perf_counter() - t0
    trace, kpis, status = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return BatchResult(
        allocation=sim_config.allocation.value,
        trace=trace,
        kpis=kpis,
        status=status,
        first_chunk_s=first,
        total_s=total,
        chunk=size,
        n_chunks=n_chunks,
    )


@dataclasses.dataclass
class JobResult:
    """What `run_job` returns: `results` (the job's allocation first, then the baseline when
    asked for), `build_s` (building the job [s]) and `x64` (whether it ran in float64)."""

    results: list[BatchResult]
    build_s: float
    x64: bool


def run_job(cfg, *, compare_baseline=False, chunk=None, progress=True) -> JobResult:
    """Build and simulate a validated `tvsjax.config.Config`. `compare_baseline`: also run
    every scenario with the `equal` allocation (no TV). `chunk`: scenarios per compiled call
    (default: all). The Python form of `tvsjax simulate` without the writing."""
    import jax
    from tqdm.auto import tqdm

    from tvsjax import config as _cfg
    from tvsjax.controller import Allocation
    from tvsjax.simulate import patches_off_if_unused

    if compare_baseline and cfg.simulation.allocation == BASELINE:
        raise UserError(
            "compare_baseline: the job's simulation.allocation is already 'equal' (the "
            "no-TV baseline); set it to 'differentiable' or 'exact'"
        )
    ctx = jax.enable_x64(True) if cfg.simulation.x64 else contextlib.nullcontext()
    with ctx:
        t0 = time.perf_counter()
        job = _cfg.build_job(cfg)
        build_s = time.perf_counter() - t0
        # no road patch coverage where no scenario uses a patch: the same values, ~6 % less
        # time (docs/timings.md, session 33); one decision for the job, so one program
        sim_config = patches_off_if_unused(job.sim_config, job.scenarios)
        configs = [sim_config]
        if compare_baseline:
            configs.append(dataclasses.replace(sim_config, allocation=Allocation.EQUAL))
        n = len(job.names)
        results = []
        with tqdm(total=n * len(configs), unit="run", desc="simulate", disable=not progress) as bar:
            for sc in configs:
                bar.set_postfix_str(sc.allocation.value)
                if progress:
                    size = n if chunk is None else max(1, min(chunk, n))
                    bar.write(f"compiling the closed loop ({sc.allocation.value} allocation) "
                              f"for batch {size}… (first call; the compilation cache keeps it)")
                results.append(run_batch(job.scenarios, sc, n, chunk, bar))
        x64 = bool(jax.config.jax_enable_x64)
    return JobResult(results=results, build_s=build_s, x64=x64)
