"""`tvsjax.devices`: a batch split over the local devices (the suite runs with two CPU devices,
tests/conftest.py). Small functions whose results are exact in float32, so the split and the
one-device results must be equal, not close."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import devices


def test_the_suite_has_two_cpu_devices():
    # conftest asks for two (TVSJAX_TEST_CPU_DEVICES=1 runs the suite on one: skip then)
    if jax.local_device_count() == 1:
        pytest.skip("suite run on one device")
    assert jax.local_device_count() == 2


@pytest.mark.parametrize(
    ("n", "exact", "expected"),
    [(1, False, 1), (2, False, 2), (3, False, 2), (4, True, 2), (3, True, 1), (5, True, 1)],
)
def test_shard_counts_on_two_devices(n, exact, expected):
    if jax.local_device_count() != 2:
        pytest.skip("written for two devices")
    assert devices.n_shards(n, exact=exact) == expected


def test_simulate_batch_device_count_on_two_devices():
    # simulate.batch_devices, the count simulate_batch splits over (and the benchmarks report):
    # n_shards of the padded split, capped by `devices`; the exact allocator on one device
    from tvsjax import simulate as sim
    from tvsjax.controller import Allocation

    if jax.local_device_count() != 2:
        pytest.skip("written for two devices")
    cfg = sim.SimConfig()
    assert [sim.batch_devices(n, cfg) for n in (1, 2, 3, 1024)] == [1, 2, 2, 2]
    assert sim.batch_devices(1024, cfg, devices=1) == 1
    assert sim.batch_devices(1024, cfg, devices=8) == 2
    assert sim.batch_devices(1024, sim.SimConfig(allocation=Allocation.EXACT)) == 1


def test_padding_repeats_the_last_element_and_unpad_drops_it():
    tree = {"a": jnp.arange(3.0), "b": jnp.arange(6).reshape(3, 2), "name": "x"}
    padded, n = devices.pad_batch(tree, 2)
    assert n == 3 and padded["name"] == "x"
    np.testing.assert_array_equal(padded["a"], [0.0, 1.0, 2.0, 2.0])
    np.testing.assert_array_equal(padded["b"][3], [4, 5])
    back = devices.unpad(padded, n)
    np.testing.assert_array_equal(back["b"], tree["b"])
    same, m = devices.pad_batch(tree, 3)
    assert m == 3 and same is tree


@pytest.mark.parametrize("chunk", [0, 2])
def test_split_batch_equals_vmap_with_gradients_of_closed_over_values(chunk):
    """vmap_sharded(f) == vmap(f), and the gradient of a mean with respect to a value every
    device closes over is the sum over the devices' slices (not one slice, not twice); the
    same with each device's slice run as a loop over chunks (chunk 2: 2 chunks per device on
    two devices, 4 on one)."""
    x = jnp.arange(8.0)  # integers: every sum below is exact in float32

    def loss(w, split):
        def f(xi):
            return w * xi + w * w

        out = devices.vmap_sharded(f, x, chunk=chunk) if split else jax.vmap(f)(x)
        return jnp.sum(out)

    for split in (False, True):
        val, g = jax.jit(jax.value_and_grad(loss), static_argnums=1)(jnp.float32(3.0), split)
        # closed form: sum(3 x + 9) = 3*28 + 72; d/dw = sum(x + 2w) = 28 + 48
        assert float(val) == 3 * 28 + 72
        assert float(g) == 28 + 48


def test_a_slice_that_is_not_whole_chunks_is_refused():
    shards = devices.n_shards(10, exact=True)  # slices of 5 (two devices) or 10: not 3s
    with pytest.raises(ValueError, match="whole number of chunks"):
        jax.jit(lambda b: devices.vmap_sharded(lambda v: 2 * v, b, shards, chunk=3))(jnp.ones(10))


@pytest.mark.parametrize("chunk", [0, 2, 4])
def test_map_reduce_sharded_keeps_items_in_order_and_sums_every_chunk_once(chunk):
    """map_reduce_sharded over 8 items split over the suite's two devices (chunk 2: two chunks
    of 2 per device; 4: the whole slice; 0: no chunking): per-item outputs in the batch's
    order, the reduced output summed over every chunk and device exactly once; with a
    gradient inside each chunk (the tuner's use), the summed chunk gradients equal the
    gradient of the whole sum. Closed forms, exact in float32 (small integers)."""
    x = jnp.arange(8.0)
    shards = devices.n_shards(8, exact=True)

    def fn(b):
        xs, static = b["x"], b["k"]
        val, g = jax.value_and_grad(lambda w: jnp.sum(w * xs + w * w))(jnp.float32(3.0))
        return static * xs, {"value": val, "dw": g}

    per_item, summed = jax.jit(
        lambda v: devices.map_reduce_sharded(fn, {"x": v, "k": 2.0}, shards, chunk))(x)
    np.testing.assert_array_equal(per_item, 2.0 * np.arange(8.0))
    # sum(3 x + 9) over the chunks = 3*28 + 9*8 = 156; d/dw = sum(x + 2w) = 28 + 48 = 76
    assert float(summed["value"]) == 156.0
    assert float(summed["dw"]) == 76.0
    with pytest.raises(ValueError, match="whole number of chunks"):
        jax.jit(lambda v: devices.map_reduce_sharded(fn, {"x": v, "k": 2.0}, shards, 3))(x)


def test_map_sharded_takes_a_pytree_with_static_leaves():
    batch = {"v": jnp.arange(4.0), "k": 2.0}

    def local(b):
        return b["v"] * b["k"]

    shards = devices.n_shards(4, exact=True)
    out = jax.jit(lambda b: devices.map_sharded(local, {"v": b, "k": 2.0}, shards))(batch["v"])
    np.testing.assert_array_equal(out, [0.0, 2.0, 4.0, 6.0])


def test_uncommitted_gives_host_arrays_with_several_devices():
    tree = {"a": jnp.ones(3)}
    out = devices.uncommitted(tree)
    if jax.local_device_count() == 1:
        assert out is tree
    else:
        assert isinstance(out["a"], np.ndarray)
