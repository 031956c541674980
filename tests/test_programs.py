"""The program cache (`tvsjax._programs`): lowered programs kept between processes with
`jax.export`, the same outputs as `equinox.filter_jit`, and every failure of the cache a
warning and a plain compile. Expected values come from the plain `filter_jit` program (the
reference the cache must reproduce bit for bit: the same StableHLO is compiled)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import _programs
from tvsjax import devices as _devices
from tvsjax._errors import UserError


@dataclasses.dataclass(frozen=True)
class Cfg:
    scale: float
    n: int


TRACED = {"f": 0}


def f(x, cfg):
    TRACED["f"] += 1
    y = x["a"] * cfg.scale + jnp.sum(x["b"]) + jnp.sin(x["a"]) ** cfg.n
    return {"y": y, "n": cfg.n, "grad": jax.grad(lambda a: jnp.sum(jnp.tanh(a) ** 2))(x["a"])}


def args(shape=(3,)):
    rng = np.random.default_rng(0)
    return {"a": jnp.asarray(rng.normal(size=shape), jnp.float32),
            "b": jnp.asarray(rng.normal(size=(2, 2)), jnp.float32)}


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """The program cache on in a fresh directory, memo and warnings reset; restored after."""
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(_programs, "_MEMO", {})
    monkeypatch.setattr(_programs, "_WARNED", set())
    return _programs.enable(tmp_path / "programs")


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_loads_instead_of_tracing(cache):
    g = _programs.jit(f, "test-f")
    ref = eqx.filter_jit(f)(args(), Cfg(2.0, 3))
    out = g(args(), Cfg(2.0, 3))
    same(out, ref)
    assert out["n"] == 3  # a static (non-array) output comes back as it is
    files = list(cache.glob("test-f-*.jaxprog"))
    assert len(files) == 1
    _programs.clear_memo()  # as a new process: only the directory remains
    traced, loaded = TRACED["f"], _programs.STATS["loaded:test-f"]
    out2 = g(args(), Cfg(2.0, 3))
    assert TRACED["f"] == traced and _programs.STATS["loaded:test-f"] == loaded + 1
    same(out2, ref)
    # in memory afterwards: neither traced nor read again
    g(args(), Cfg(2.0, 3))
    assert TRACED["f"] == traced and _programs.STATS["loaded:test-f"] == loaded + 1


@pytest.mark.parametrize("on", [True, False])
def test_a_program_compiled_ahead_serves_the_next_call(on, tmp_path, monkeypatch):
    """`jit(...).lower(*args).compile()` (the tuner step compiles two programs this way, in
    parallel): the next call with such arguments compiles nothing and returns what
    `filter_jit` returns; with the program cache on (an exported program) and off."""
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(_programs, "_MEMO", {})
    if on:
        _programs.enable(tmp_path / "programs")
    g = _programs.jit(f, "test-ahead")
    x = args((5,))
    lowered = g.lower(x, Cfg(3.0, 2))
    if on:  # the exported program's output structure, before it is compiled
        assert lowered.out_info["y"].shape == (5,) and lowered.out_info["n"] == 2
    lowered.compile()
    compiled = []

    def count(event, duration, **kw):
        compiled.append(event) if event.endswith("backend_compile_duration") else None

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        out = g(x, Cfg(3.0, 2))
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert compiled == []
    same(out, eqx.filter_jit(f)(x, Cfg(3.0, 2)))


def test_signature_and_remember(monkeypatch):
    monkeypatch.setattr(_programs, "_MEMO", {})
    base = _programs.signature((args(), Cfg(2.0, 3)))
    assert base == _programs.signature((args(), Cfg(2.0, 3))) and len(base) == 32
    assert base != _programs.signature((args((4,)), Cfg(2.0, 3)))
    assert base != _programs.signature((args(), Cfg(2.0, 4)))
    built = []
    for _ in range(2):
        assert _programs.remember(base, lambda: built.append(1) or "ready") == "ready"
    assert built == [1]  # once per key
    _programs.clear_memo()  # forgotten like the loaded programs: prepared again
    _programs.remember(base, lambda: built.append(1))
    assert built == [1, 1]


def test_key_separates_statics_shapes_and_names(cache):
    g, h = _programs.jit(f, "test-f"), _programs.jit(f, "test-h")
    base = _programs.program_key("test-f", (args(), Cfg(2.0, 3)))
    assert base == _programs.program_key("test-f", (args(), Cfg(2.0, 3)))
    assert base != _programs.program_key("test-f", (args(), Cfg(2.0, 4)))
    assert base != _programs.program_key("test-f", (args((4,)), Cfg(2.0, 3)))
    assert base != _programs.program_key("test-h", (args(), Cfg(2.0, 3)))
    same(g(args(), Cfg(2.0, 4)), eqx.filter_jit(f)(args(), Cfg(2.0, 4)))
    same(g(args((4,)), Cfg(2.0, 3)), eqx.filter_jit(f)(args((4,)), Cfg(2.0, 3)))
    h(args(), Cfg(2.0, 3))
    assert len(list(cache.glob("test-f-*"))) == 2 and len(list(cache.glob("test-h-*"))) == 1


def test_a_corrupt_entry_is_rebuilt(cache):
    g = _programs.jit(f, "test-f")
    g(args(), Cfg(1.0, 2))
    (entry,) = cache.glob("test-f-*")
    entry.write_bytes(b"not a program")
    _programs.clear_memo()
    with pytest.warns(RuntimeWarning, match="cannot read"):
        out = g(args(), Cfg(1.0, 2))
    same(out, eqx.filter_jit(f)(args(), Cfg(1.0, 2)))
    _programs.clear_memo()
    loaded = _programs.STATS["loaded:test-f"]
    g(args(), Cfg(1.0, 2))  # the entry was replaced by a readable one
    assert _programs.STATS["loaded:test-f"] == loaded + 1


def test_an_unwritable_directory_warns_and_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(_programs, "_MEMO", {})
    monkeypatch.setattr(_programs, "_WARNED", set())
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setattr(_programs, "_DIR", blocker)  # entries would go under a regular file
    with pytest.warns(RuntimeWarning, match="cannot write"):
        out = _programs.jit(f, "test-f")(args(), Cfg(1.5, 2))
    same(out, eqx.filter_jit(f)(args(), Cfg(1.5, 2)))


class Opaque:  # the default repr names an address, not the value
    __hash__ = object.__hash__


def test_an_unstable_static_repr_is_not_cached(cache):
    def k(x, o):
        return x["a"] * 2.0

    with pytest.warns(RuntimeWarning, match="no stable repr"):
        out = _programs.jit(k, "test-k")(args(), Opaque())
    np.testing.assert_array_equal(np.asarray(out), np.asarray(args()["a"] * 2.0))
    assert not list(cache.iterdir())


def test_a_program_jax_export_cannot_serialise_falls_back(cache):
    def with_callback(x):  # host callbacks cannot be exported
        y = jax.pure_callback(lambda a: np.asarray(a) * 3.0,
                              jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return y + 1.0

    x = jnp.arange(3.0)
    with pytest.warns(RuntimeWarning, match="cannot be exported"):
        out = _programs.jit(with_callback, "test-cb")(x)
    np.testing.assert_array_equal(np.asarray(out), np.arange(3.0) * 3.0 + 1.0)
    assert not list(cache.iterdir())
    assert _programs.STATS["fallback:test-cb"] >= 1


def test_user_errors_are_raised_as_they_are(cache, recwarn):
    def bad(x):
        raise UserError("bad input: say what to fix")

    with pytest.raises(UserError, match="say what to fix"):
        _programs.jit(bad, "test-bad")(jnp.ones(2))
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_off_means_plain_filter_jit(tmp_path, monkeypatch):
    monkeypatch.setattr(_programs, "_DIR", None)
    out = _programs.jit(f, "test-f")(args(), Cfg(3.0, 1))
    same(out, eqx.filter_jit(f)(args(), Cfg(3.0, 1)))
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="letters, digits"):
        _programs.jit(f, "bad name/../x")


def test_a_sharded_program_round_trips(cache):
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two CPU devices (tests/conftest.py makes them)")

    def sharded(batch, scale):
        return _devices.vmap_sharded(lambda r: jnp.cumsum(r) * scale, batch, shards=2)

    batch = jnp.asarray(np.random.default_rng(1).normal(size=(4, 5)), jnp.float32)
    g = _programs.jit(sharded, "test-sharded")
    ref = eqx.filter_jit(sharded)(batch, 0.5)
    same(g(batch, 0.5), ref)
    _programs.clear_memo()
    loaded = _programs.STATS["loaded:test-sharded"]
    same(g(batch, 0.5), ref)
    assert _programs.STATS["loaded:test-sharded"] == loaded + 1


class _Pair(eqx.Module):
    a: jax.Array
    b: jax.Array


def test_an_output_structure_pickle_cannot_keep_is_not_stored(cache):
    """An equinox Module's structure does not survive pickling (equinox's field sentinel comes
    back as another object, and unflattening the loaded structure fails): such a program is
    not written to the cache (reported once), and later calls trace it again instead of
    failing."""
    g = _programs.jit(lambda x: _Pair(x, 2 * x), "test-module-out")
    x = jnp.arange(3.0)
    with pytest.warns(RuntimeWarning, match="does not survive pickling"):
        out = g(x)
    assert isinstance(out, _Pair)
    np.testing.assert_array_equal(np.asarray(out.b), [0.0, 2.0, 4.0])
    assert not list(cache.glob("test-module-out-*"))
    _programs.clear_memo()  # as a new process: nothing on disk, traced again
    np.testing.assert_array_equal(np.asarray(g(x).b), [0.0, 2.0, 4.0])


def _rows(batch, scale):
    """(a replicated total, per-row results split along the batch on two devices)."""
    rows = _devices.vmap_sharded(lambda r: jnp.cumsum(r) * scale, batch, shards=2)
    rows = jax.lax.with_sharding_constraint(rows, _devices.along_batch(2))
    return jnp.sum(rows), rows


def _rows_placement(out, n):
    return [_devices.replicated(n), _devices.along_batch(n)]


@pytest.mark.parametrize("on", [True, False])
def test_a_batch_split_output_keeps_its_placement_into_the_next_program(on, tmp_path,
                                                                         monkeypatch):
    """`jit(..., out_placement=...)` (the tuner's forward program leaves its residuals split
    over the devices): a cached program's outputs are placed as the rule says, like
    `filter_jit`'s by the function's own constraint; a program taking them back compiles once
    for that placement and nothing on the next call; the values are `filter_jit`'s."""
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two CPU devices (tests/conftest.py makes them)")
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(_programs, "_MEMO", {})
    if on:
        _programs.enable(tmp_path / "programs")
    produce = _programs.jit(_rows, "test-rows", out_placement=_rows_placement)
    consume = _programs.jit(lambda rows, w: jnp.sum(rows * w, axis=1), "test-consume")
    batch = jnp.asarray(np.random.default_rng(2).normal(size=(4, 5)), jnp.float32)
    total, rows = produce(batch, 0.5)
    assert rows.sharding == _devices.along_batch(2)
    assert total.sharding.is_fully_replicated
    same((total, rows), eqx.filter_jit(_rows)(batch, 0.5))
    w = np.linspace(0.0, 1.0, 5, dtype=np.float32)
    same(consume(rows, w), jnp.sum(np.asarray(rows) * w, axis=1))
    again, compiled = batch * 2, []

    def count(event, duration, **kw):
        compiled.append(event) if event.endswith("backend_compile_duration") else None

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        total, rows = produce(again, 0.5)
        out = consume(rows, w)
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert compiled == []
    same(out, jnp.sum(np.asarray(rows) * w, axis=1))


def test_a_wrong_out_placement_is_reported_and_the_call_goes_on(cache):
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two CPU devices (tests/conftest.py makes them)")
    bad = _programs.jit(_rows, "test-bad-rows",
                        out_placement=lambda out, n: [_devices.replicated(n)])
    batch = jnp.ones((4, 5), jnp.float32)
    with pytest.warns(RuntimeWarning, match="out_placement gave 1 placements for 2 output"):
        out = bad(batch, 1.0)
    same(out, eqx.filter_jit(_rows)(batch, 1.0))


KEY_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from test_tune import small_spec
    from tvsjax import _programs, config
    from tvsjax import devices
    from tvsjax.tuning import step as S
    spec = small_spec()
    job = config.build_job(spec.train)
    cp0 = jax.tree.map(lambda a: a[0], job.scenarios.controller)
    theta = S.init_theta(spec.names, cp0)
    opt, _ = S.make_step(spec, job.sim_config)
    objective, robust = S._static(spec)
    items = tuple(sorted(spec.tune.items()))
    b = spec.tune["batch_size"]
    sc = devices.take_rows(job.scenarios, np.arange(b))
    a = devices.uncommitted((theta, opt.init(theta)))
    fargs = (a[0], sc, jnp.ones(b), jnp.asarray(0.0), job.sim_config, objective, robust)
    split = _programs.signature(fargs)  # the two-program step's keys (S.splits)
    print(split, _programs.program_key("tuner-forward", (split, *fargs)),
          _programs.program_key("tuner-step", (*a, sc, jnp.ones(b), jnp.asarray(0.0),
                                jnp.asarray(True), job.sim_config, objective, robust, items)))
""")


def test_the_tuner_step_key_is_the_same_in_every_process():
    # the keys must not depend on addresses or hash seeds, or a warm start never finds its
    # entries: the one-program step's, and the two-program step's forward key and the
    # signature its backward program is keyed by
    keys = set()
    for seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", KEY_SCRIPT], capture_output=True, text=True,
                             env={**os.environ, "PYTHONHASHSEED": seed},
                             cwd=Path(__file__).parent, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        keys.add(out.stdout.strip().splitlines()[-1])
    assert len(keys) == 1
    split, forward, step = keys.pop().split()
    assert (len(split), len(forward), len(step)) == (32, 64, 64)
