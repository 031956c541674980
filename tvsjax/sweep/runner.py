"""The compiled chunk function: one jit-compiled, vmapped call per chunk of design points, shared
by every chunk (and, one copy per device, by every device).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from tvsjax import config as _config
from tvsjax import params as _params
from tvsjax._host import usable_cores
from tvsjax.sweep.spec import SweepSpec

# --- the compiled chunk function -----------------------------------------------------------------


def float64_mode(flag: bool):
    import jax

    return jax.enable_x64(True) if flag else contextlib.nullcontext()


def apply_values(scenario, names: Sequence[str], values):
    """`scenario` with `names[j]` set to `values[j]` (works on traced values)."""
    for j, name in enumerate(names):
        scenario = _params.set(scenario, name, values[j])
    return scenario


MAX_PARALLEL_COMPILES = 4
"""Most XLA compiles `compile_all` runs at once: each takes about 1.4 cores and a few hundred
MB while it runs (docs/timings.md, session 28)."""


def compile_all(lowered: Sequence[Any]) -> list:
    """`[l.compile() for l in lowered]`, the compiles run at the same time in threads (at most
    `MAX_PARALLEL_COMPILES` and one per core): XLA's compile releases the GIL, and the
    per-device programs of a `ChunkRunner` are the same program placed on different devices
    (JAX's compilation cache keys CPU programs by device, so each compiles). Every thread is
    waited for before this returns or raises: a process that exits while XLA compiles in
    another thread aborts."""
    workers = min(len(lowered), MAX_PARALLEL_COMPILES, usable_cores())
    if workers <= 1:
        return [low.compile() for low in lowered]
    with ThreadPoolExecutor(workers, thread_name_prefix="tvsjax-compile") as pool:
        futures = [pool.submit(low.compile) for low in lowered]
        try:
            return [f.result() for f in futures]
        finally:
            for f in futures:
                f.cancel()  # not started yet: never run; running ones are joined on exit


PATCH_GEOMETRY = ("patch_box", "edge")
"""`Surface` fields that decide whether a road patch slot is in use (`surface.patches_in_use`)."""


def moves_patches(names: Sequence[str]) -> bool:
    """Whether a swept parameter name can change which road patch slots are in use: a name
    with a `PATCH_GEOMETRY` component ("plant.surface.patch_box[0]", "plant.surface.edge")."""
    return any(part.split("[")[0] in PATCH_GEOMETRY for n in names for part in n.split("."))


class ChunkRunner:
    """Simulate chunks of design points with ONE compiled program.

    `run(values)` takes (m, d) parameter values (m <= `size`), pads them to `size` rows by
    repeating the last one, and returns (kpis (m, K) float64, status (m,) int64).

    With several `devices`, `run_group` runs one chunk PER DEVICE at the same time: each
    device holds its chunk (`jax.sharding.SingleDeviceSharding`), so `size` bounds the memory
    of every device, and each runs the same single-device program, compiled once per device
    and dispatched asynchronously. **Why not one `NamedSharding`-partitioned program:** XLA
    emits slightly different floating-point code for a partitioned program, and the closed
    loop amplifies last-bit differences ~1e3-1e4 times (measured: up to 1e-3 relative in
    float32 on peak KPIs); with the per-device program the multi-device table is bit-identical
    to the single-device one (tested), as Ray's is.
    `run_group(blocks)` runs up to n_devices chunks in one call.
    """

    def __init__(
        self,
        base,
        sim_config,
        names: Sequence[str],
        kpis: Sequence[str],
        size: int,
        *,
        devices: Sequence[Any] | None = None,
        x64: bool = False,
    ):
        import jax

        self.base = base
        self.sim_config = sim_config
        self.names = tuple(names)
        self.kpis = tuple(kpis)
        self.x64 = x64
        self.devices = list(devices) if devices is not None and len(devices) > 1 else None
        self.n_devices = len(self.devices) if self.devices else 1
        self.size = size
        self.compile_s: float | None = None
        self._compiled = None
        self._placements = None
        if self.devices:
            from jax.sharding import SingleDeviceSharding

            self._placements = [SingleDeviceSharding(d) for d in self.devices]
        names_, kpis_ = self.names, self.kpis

        def one(base, row):
            import jax.numpy as jnp

            from tvsjax.simulate import simulate

            res = simulate(apply_values(base, names_, row), sim_config)
            return jnp.stack([res.kpis[k] for k in kpis_]), res.status

        self._fn = jax.jit(jax.vmap(one, in_axes=(None, 0)))

    @classmethod
    def from_spec(cls, spec: SweepSpec, *, devices=None) -> ChunkRunner:
        """The runner of a sweep spec: its job's first scenario as the base, its job's
        simulation settings, but without the road patch coverage where the base uses no patch
        and no swept name can move one (`moves_patches`): the same KPIs bit for bit, ~6 % less
        time (`simulate.patches_off_if_unused`; a design point that does use a patch is then
        flagged INVALID_INPUT rather than run without it, `SimConfig.surface_patches`)."""
        x64 = spec.job.simulation.x64
        with float64_mode(x64):
            job = _config.build_job(spec.job)
            import jax

            from tvsjax.simulate import patches_off_if_unused

            base = jax.tree.map(lambda a: a[0], job.scenarios)
            sim_config = job.sim_config
            if not moves_patches(spec.names):
                sim_config = patches_off_if_unused(sim_config, base)
        return cls(base, sim_config, spec.names, spec.kpis, spec.chunk, devices=devices, x64=x64)

    def _args(self, values: np.ndarray, device: int = 0):
        import jax
        import jax.numpy as jnp

        with float64_mode(self.x64):
            vals = jnp.asarray(values, dtype=jnp.result_type(float))
            base = self.base
            if self._placements is not None:
                base = jax.device_put(base, self._placements[device])
                vals = jax.device_put(vals, self._placements[device])
        return base, vals

    def compile(self) -> float:
        """Compile (ahead of time, once per device) and return the compile time [s];
        idempotent. With several devices the programs are lowered one after the other (one
        trace) and compiled at the same time (`compile_all`)."""
        if self._compiled is None:
            t0 = time.perf_counter()
            with float64_mode(self.x64):
                zeros = np.zeros((self.size, len(self.names)))
                lowered = [self._fn.lower(*self._args(zeros, i)) for i in range(self.n_devices)]
                self._compiled = compile_all(lowered)
            self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def run(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """KPIs (m, K) and status (m,) of one chunk of m <= `size` points."""
        return self.run_group([values])[0]

    def run_group(self, blocks: Sequence[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Up to `n_devices` chunks at once, one per device."""
        import jax

        if not 1 <= len(blocks) <= self.n_devices:
            raise ValueError(f"1..{self.n_devices} chunks per call, got {len(blocks)}")
        padded = []
        for values in blocks:
            values = np.asarray(values, dtype=float)
            m = values.shape[0]
            if not 1 <= m <= self.size or values.shape[1:] != (len(self.names),):
                raise ValueError(
                    f"values must be (1..{self.size}, {len(self.names)}): {values.shape}"
                )
            padded.append(values[np.minimum(np.arange(self.size), m - 1)])
        self.compile()
        with float64_mode(self.x64):
            # dispatch every chunk to its device first (asynchronous), then collect
            pending = [self._compiled[i](*self._args(v, i)) for i, v in enumerate(padded)]
            fetched = jax.device_get(pending)
        out = []
        for (kp, st), values in zip(fetched, blocks, strict=True):
            m = len(values)
            out.append((np.asarray(kp, dtype=np.float64)[:m], np.asarray(st, dtype=np.int64)[:m]))
        return out
