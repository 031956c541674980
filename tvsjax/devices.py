"""Spreading a batch of scenarios over the local devices (one concept: data parallelism).

Every batched program of tvsjax is a `jax.vmap` of a pure single-vehicle function. Where JAX
sees more than one local device of its default backend (several GPUs; or several CPU devices,
which the `tvsjax` command creates, one per usable core, `tvsjax.cli.xla.apply_cpu_devices`),
the batch is split along its leading axis with `jax.shard_map` and each device runs the same
vmapped program on its slice: no communication inside the closed loop, a reduction (a mean
loss, its gradient) only at the end. With one device (the library's default on CPU) nothing
changes: the functions below return the plain vmap. The test suite runs on two CPU devices.

Why: one XLA CPU program gets little from a second core (the elementwise kernels of a closed
loop are too small for its intra-op thread pool), so on the 2-core development machine the
closed loop at batch 1024 ran 1.2× faster with two cores than with one, and 2× faster split
over two CPU devices (docs/timings.md, session 9; in session 32 one device's program kept 1.6
cores busy at under half the rate of two devices). On GPUs the same code splits a batch over
the cards.

Results: each device's program is the single-device program of the smaller batch, but XLA
compiles a multi-device program with its SPMD pipeline, whose float32 rounding differs from the
single-device one (measured: KPIs of 2 s closed loops agree to ~2e-5 relative; the same batch on
the same device count is bit-identical run to run).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["AXIS", "along_batch", "batch_size", "map_reduce_sharded", "map_sharded", "n_shards",
           "pad_batch", "replicated", "take_rows", "uncommitted", "unpad",
           "vmap_sharded"]  # fmt: skip

AXIS = "batch"
"""Name of the mesh axis a batch is split along."""


def batch_size(tree: Any) -> int:
    """Length of the leading axis of the array leaves of `tree` (all must agree)."""
    sizes = {int(a.shape[0]) for a in jax.tree.leaves(tree) if eqx.is_array(a)}
    if len(sizes) != 1:
        raise ValueError(f"batched leaves must share one leading axis length, got {sorted(sizes)}")
    return sizes.pop()


def take_rows(tree: Any, idx) -> Any:
    """Rows `idx` of every array leaf (a sub-batch of scenarios), as NumPy arrays. Gathered on
    the host: an eager JAX gather per leaf cost ~0.7 ms each on the development VM, ~80 ms per
    minibatch of the default tuning job's 115 scenario leaves (a third of its step), and
    compiled one small program per leaf shape; a jitted program reads the NumPy rows as it
    reads arrays. On a GPU the batch is copied to the host once, not per call: a `jax.Array`
    keeps the host copy `np.asarray` made (jax 0.10 `ArrayImpl._value`; a CPU array is a
    view, no copy)."""
    idx = np.asarray(idx)
    return jax.tree.map(lambda a: np.asarray(a)[idx], tree)


def n_shards(n: int, *, exact: bool) -> int:
    """How many local devices a batch of `n` is split over. With `exact`, the largest count
    that divides `n` (for callers that do not pad the batch). Otherwise the batch will be
    padded (`pad_batch`): the fewest devices that give each the shortest slice, ceil(n/D) for
    D local devices, so the padding is less than one slice (n = 17 on 16 devices: 9 devices of
    2, not 16 of 2)."""
    n = max(int(n), 1)
    d = min(jax.local_device_count(), n)
    if exact:
        while n % d:
            d -= 1
        return d
    per = -(-n // d)
    return -(-n // per)


def pad_batch(tree: Any, multiple: int) -> tuple[Any, int]:
    """`tree` with its leading axis padded to a multiple of `multiple` by repeating the last
    element (the copies' results are dropped by the caller), and the original length."""
    n = batch_size(tree)
    m = -(-n // multiple) * multiple
    if m == n:
        return tree, n
    idx = np.minimum(np.arange(m), n - 1)
    return jax.tree.map(lambda a: a[idx] if eqx.is_array(a) else a, tree), n


def _mesh(shards: int) -> Mesh:
    return Mesh(np.array(jax.local_devices()[:shards]), (AXIS,))


def replicated(shards: int) -> NamedSharding:
    """The placement of a value held whole on each of the first `shards` local devices (the
    devices `map_sharded` splits a batch over)."""
    return NamedSharding(_mesh(shards), P())


def along_batch(shards: int) -> NamedSharding:
    """The placement of a value split along its leading axis over the first `shards` local
    devices, as `map_sharded` splits a batch (the leading axis must be a multiple of
    `shards`)."""
    return NamedSharding(_mesh(shards), P(AXIS))


def vmap_sharded(fn: Callable, batch: Any, shards: int | None = None, chunk: int = 0) -> Any:
    """`jax.vmap(fn)(batch)`, split over `shards` local devices (default: `n_shards(n,
    exact=True)`) with `jax.shard_map`; for use inside `jit`. The batch length must be a
    multiple of `shards`. `fn` may close over traced values (parameters being differentiated):
    they are replicated on every device, and their cotangents summed over the devices.

    `chunk` > 0 smaller than a device's slice: the slice runs as a loop over chunks of `chunk`
    (`jax.lax.map` with `batch_size`; a scan in reverse mode too), which keeps a large batch's
    working set in cache (`tvsjax.simulate.CPU_CHUNK`); the slice must then be a whole number
    of chunks (`pad_batch` to `shards * chunk`), so no second program is compiled for a
    remainder."""
    if shards is None:
        shards = n_shards(batch_size(batch), exact=True)

    def local(b):
        n = batch_size(b)
        k = _chunk_length(n, chunk)
        return jax.lax.map(fn, b, batch_size=k) if k < n else jax.vmap(fn)(b)

    return map_sharded(local, batch, shards)


def _chunk_length(n: int, chunk: int) -> int:
    """Scenarios per chunk of a device's slice of `n`: `chunk` when 0 < chunk < n, else the
    whole slice; a slice that is not a whole number of chunks is refused."""
    k = chunk if 0 < chunk < n else n
    if n % k:
        raise ValueError(f"a device's slice of {n} is not a whole number of chunks of {k}: "
                         "pad the batch to a multiple of shards * chunk")
    return k


def map_sharded(local: Callable, batch: Any, shards: int) -> Any:
    """`local(batch)` for a function `local` of a whole batch (leading axis in and out), each
    of `shards` devices running it on its slice (`shards` = 1: just `local(batch)`)."""
    if shards <= 1:
        return local(batch)
    arrays, static = eqx.partition(batch, eqx.is_array)

    def body(a):
        return local(eqx.combine(a, static))

    # check_vma off: the closed loop's lax.cond branches mix replicated constants with per-device
    # values, which the varying-axis checker would make us annotate by hand; every output is
    # per-device along the batch axis anyway.
    sharded = jax.shard_map(
        body, mesh=_mesh(shards), in_specs=P(AXIS), out_specs=P(AXIS), check_vma=False
    )
    return sharded(arrays)


def map_reduce_sharded(fn: Callable, batch: Any, shards: int, chunk: int = 0) -> tuple[Any, Any]:
    """`fn` applied to chunks of a batch split over `shards` devices, for use inside `jit`:
    `fn(chunk_batch) -> (per_item, summed)`, where `per_item`'s leaves have the chunk's leading
    axis and `summed`'s leaves do not. Returns `per_item` for the whole batch (in order) and the
    sum of `summed` over every chunk and device. Each device's slice runs as a loop over chunks
    of `chunk` (`jax.lax.map`; 0 or at least the slice: the slice in one call), so the batch
    must be padded to a multiple of `shards * chunk` (`pad_batch`) when chunking.

    For a reverse pass per chunk (the tuner's gradient, `tvsjax.tuning.step`): `fn` computes
    the chunk's forward and backward pass, and nothing of one chunk's pass is kept while the
    next runs, unlike reverse mode through `vmap_sharded`'s loop over chunks, which keeps every
    chunk's residuals until the backward pass reaches it."""

    def local(b):
        n = batch_size(b)
        k = _chunk_length(n, chunk)
        if k == n:
            per_item, summed = fn(b)
        else:
            arrays, static = eqx.partition(b, eqx.is_array)
            chunks = jax.tree.map(lambda a: a.reshape((n // k, k) + a.shape[1:]), arrays)
            per_item, summed = jax.lax.map(lambda a: fn(eqx.combine(a, static)), chunks)
            per_item = jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), per_item)
            summed = jax.tree.map(lambda a: a.sum(axis=0), summed)
        return per_item, jax.tree.map(lambda a: a[None], summed)  # one row per device

    per_item, summed = map_sharded(local, batch, shards)
    return per_item, jax.tree.map(lambda a: a.sum(axis=0), summed)


def uncommitted(tree: Any) -> Any:
    """`tree` as host NumPy arrays where there are several local devices (with one: unchanged).
    The outputs of a program split over several devices are committed to all of them; a loop
    that feeds them back (a tuner's parameters and optimiser state) passes them uncommitted, so
    every call sees the same input placement and the program compiles once, and programs that
    run on one device accept them too."""
    if jax.local_device_count() == 1:
        return tree
    return jax.device_get(tree)


def unpad(tree: Any, n: int) -> Any:
    """The first `n` entries of every leading axis of `tree` (undoes `pad_batch`)."""
    return jax.tree.map(lambda a: a[:n] if eqx.is_array(a) and a.shape[0] != n else a, tree)
