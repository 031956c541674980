"""`tvsjax._numerics`' float32 trigonometry (`sincos`, `tan`, `sin_within_half_pi`, `atan2`)
against the exact functions: NumPy's float64 `sin`, `cos`, `tan`, `arctan2` of the same float32
inputs.

The bounds are the module docstring's: within 1.5e-7 for sin and cos (float32's spacing at 1
is 1.19e-7, so about one unit there), 3e-7 for atan2's angle in [−π, π] (the spacing at π is
2.4e-7). Derivatives must be the exact ones (cos, −sin; (x·dy − y·dx)/(x² + y²)), and float64
inputs must take the library's functions bit for bit. `all_finite` is checked against its
definition, the per-leaf `np.isfinite(...).all()`, and `depends_on` against the values, types
and derivatives of the tree it is given.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax._numerics import as_float, atan2, sin_within_half_pi, sincos, tan

F32_AT_1 = float(np.spacing(np.float32(1.0)))  # 1.19e-7


def _angles(limit: float, n: int = 1 << 16) -> np.ndarray:
    rng = np.random.default_rng(21)
    x = rng.uniform(-limit, limit, n)
    k = np.arange(-8, 9)  # the reduction's switching points: multiples of π/4, and their ulps
    edges = np.concatenate([k * np.pi / 4, k * np.pi / 4 * (1 + 1e-7), k * np.pi / 4 * (1 - 1e-7)])
    return np.concatenate([x, edges, [0.0, -0.0, 1e-30, -1e-30, limit, -limit]]).astype(np.float32)


@pytest.mark.parametrize("limit", [np.pi / 2, 30.0, 1e4])
def test_sincos_matches_float64_within_about_one_float32_unit(limit):
    x = _angles(limit)
    s, c = jax.jit(sincos)(jnp.asarray(x))
    assert s.dtype == c.dtype == jnp.float32
    x64 = x.astype(np.float64)
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(x64))) <= 1.5e-7
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(x64))) <= 1.5e-7
    # exact at 0 (the sign of zero is not kept: sin(−0) gives +0)
    s0, c0 = sincos(jnp.asarray([0.0, -0.0], jnp.float32))
    assert np.asarray(c0).tolist() == [1.0, 1.0] and np.asarray(s0).tolist() == [0.0, 0.0]


def test_sin_within_half_pi_matches_float64_on_its_interval():
    u = np.concatenate([np.linspace(-np.pi / 2, np.pi / 2, 100001), [1e-30, np.pi / 2]])
    u = u.astype(np.float32)
    s = np.asarray(jax.jit(sin_within_half_pi)(jnp.asarray(u)), np.float64)
    assert np.max(np.abs(s - np.sin(u.astype(np.float64)))) <= 1.5e-7
    # its derivative is the polynomial's, within a few float32 units of cos
    du = jax.vmap(jax.grad(sin_within_half_pi))(jnp.asarray(u))
    assert np.max(np.abs(np.asarray(du, np.float64) - np.cos(u.astype(np.float64)))) <= 5e-7


def test_tan_matches_float64_relatively_on_slip_angles():
    x = np.linspace(-1.4, 1.4, 20001).astype(np.float32)
    t = np.asarray(tan(jnp.asarray(x)), np.float64)
    ref = np.tan(x.astype(np.float64))
    rel = np.abs(t - ref) / np.maximum(np.abs(ref), 1e-30)
    assert np.max(rel[x != 0]) <= 4 * F32_AT_1
    assert np.all(t[x == 0] == 0.0)


def test_atan2_matches_float64_in_every_quadrant_and_at_signed_zeros():
    rng = np.random.default_rng(22)
    y = rng.uniform(-10, 10, 1 << 16)
    x = rng.uniform(-10, 10, 1 << 16)
    y[:1000] *= 1e-5  # near the x axis
    x[1000:2000] *= 1e-5  # near the y axis
    axes = np.array([1.0, -1.0, 0.0, -0.0, 3.0, -3.0])
    yy, xx = (a.ravel() for a in np.meshgrid(axes, axes))
    y = np.concatenate([y, yy, [1e-30, 2.0, -2.0]]).astype(np.float32)
    x = np.concatenate([x, xx, [5.0, 2.0, 2.0]]).astype(np.float32)
    a = np.asarray(jax.jit(atan2)(jnp.asarray(y), jnp.asarray(x)), np.float64)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.max(np.abs(a - ref)) <= 3e-7
    # IEEE's signed-zero cases, as jnp.arctan2: ±0 for x = +0, ±π for x = −0
    a32 = np.asarray(atan2(jnp.asarray(yy, jnp.float32), jnp.asarray(xx, jnp.float32)))
    lib = np.asarray(jnp.arctan2(jnp.asarray(yy, jnp.float32), jnp.asarray(xx, jnp.float32)))
    np.testing.assert_array_equal(np.signbit(a32), np.signbit(lib))
    assert np.max(np.abs(a32 - lib)) <= 3e-7
    # broadcasting as jnp.arctan2: a scalar x against an array y
    assert atan2(jnp.ones(3, jnp.float32), 2.0).shape == (3,)


def test_derivatives_are_the_exact_ones_to_any_order():
    x = jnp.asarray(np.linspace(-7.0, 7.0, 57), jnp.float32)
    s, c = sincos(x)
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x)
    np.testing.assert_array_equal(ds, c)  # cos x, by the same polynomials
    np.testing.assert_array_equal(dc, -s)
    d2 = jax.vmap(jax.grad(jax.grad(lambda v: sincos(v)[0])))(x)
    np.testing.assert_array_equal(d2, -s)
    x64 = np.asarray(x, np.float64)
    dt = jax.vmap(jax.grad(tan))(jnp.asarray(np.linspace(-1.2, 1.2, 25), jnp.float32))
    np.testing.assert_allclose(dt, 1.0 / np.cos(np.linspace(-1.2, 1.2, 25)) ** 2, rtol=5e-7)
    assert np.max(np.abs(np.asarray(ds, np.float64) - np.cos(x64))) <= 1.5e-7
    # atan2: (∂/∂y, ∂/∂x) = (x, −y)/(x² + y²); 0 at the origin, where it is undefined
    y, xx = np.float32(0.3), np.float32(-1.7)
    gy, gx = jax.grad(atan2, argnums=(0, 1))(y, xx)
    r2 = float(y) ** 2 + float(xx) ** 2
    np.testing.assert_allclose([gy, gx], [float(xx) / r2, -float(y) / r2], rtol=3e-7)
    g0 = jax.grad(atan2, argnums=(0, 1))(np.float32(0.0), np.float32(0.0))
    assert [float(g) for g in g0] == [0.0, 0.0]
    hess = jax.hessian(atan2, argnums=(0, 1))(y, xx)
    ref = jax.hessian(jnp.arctan2, argnums=(0, 1))(y, xx)
    np.testing.assert_allclose(np.asarray(hess, np.float64), np.asarray(ref, np.float64),
                               rtol=1e-6)


def test_float64_takes_the_library_functions_bit_for_bit(x64):
    x = jnp.asarray(np.linspace(-20.0, 20.0, 101))
    assert x.dtype == jnp.float64
    s, c = sincos(x)
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))
    np.testing.assert_array_equal(tan(x / 20), jnp.tan(x / 20))
    np.testing.assert_array_equal(atan2(x, x[::-1]), jnp.arctan2(x, x[::-1]))
    np.testing.assert_array_equal(sin_within_half_pi(x / 20), jnp.sin(x / 20))


def test_all_finite_is_the_per_leaf_test_over_every_inexact_leaf():
    """`all_finite` (the closed loop's NaN guard, the allocator's and the validity check's
    input tests) against its definition, the `and` of `np.isfinite(leaf).all()` over the float
    and complex leaves: one non-finite entry anywhere (NaN, ±inf, a complex NaN) makes it False,
    integer and boolean leaves are not looked at, a tree without inexact leaves is True, and
    under `vmap` each item gets its own flag."""
    from tvsjax._numerics import all_finite

    def reference(tree):
        return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree)
                   if np.issubdtype(np.asarray(x).dtype, np.inexact))

    base = {"s": jnp.float32(1.0), "v": jnp.arange(4.0), "m": jnp.ones((2, 3)),
            "i": jnp.array([1, 2], jnp.int32), "b": jnp.array(True), "z": jnp.array([1 + 2j])}
    cases = [base]
    for key, idx in (("s", ()), ("v", 2), ("m", (1, 2)), ("z", 0)):
        for bad in (np.nan, np.inf, -np.inf):
            tree = dict(base)
            tree[key] = base[key].at[idx].set(bad) if idx != () else jnp.float32(bad)
            cases.append(tree)
    for tree in cases:
        assert bool(jax.jit(all_finite)(tree)) == reference(tree)
    assert not reference(cases[1]) and reference(cases[0])  # the cases include both answers
    assert bool(all_finite({"i": jnp.arange(3)})) and bool(all_finite([]))
    batch = jnp.stack([jnp.arange(4.0), jnp.array([0.0, np.nan, 1.0, 2.0]), jnp.zeros(4)])
    flags = jax.vmap(lambda row: all_finite({"row": row, "c": jnp.float32(2.0)}))(batch)
    np.testing.assert_array_equal(np.asarray(flags), [True, False, True])


def test_depends_on_keeps_values_types_and_derivatives():
    """`depends_on` (the closed loop's initial carry): every value bit for bit (−0.0 and NaN
    included), every leaf's shape, dtype and weak type unchanged, integer, boolean and weakly
    typed leaves untouched, a PRNG key and an empty leaf of `source` skipped; `source`'s
    tangent (here NaN) reaches the tied leaves as exact zeros (the select is on a constant),
    and a gradient through a scan whose initial carry is tied is the untied one, bit for bit.
    That the tie ends `lax.scan`'s fixed points at their first pass is checked on the closed
    loop (tests/test_simulate.py)."""
    from tvsjax._numerics import depends_on

    tree = {"f": jnp.array([0.0, -0.0, np.nan, 1.5], jnp.float32), "s": jnp.float32(-0.0),
            "i": jnp.array([1, 2], jnp.int32), "b": jnp.array(True), "w": jnp.asarray(2.0),
            "n": np.zeros(3, np.float32)}
    source = {"p": jnp.float32(3.0), "v": jnp.arange(3.0), "k": jnp.int32(7),
              "key": jax.random.key(0), "e": jnp.zeros((0,))}  # a PRNG key and an empty leaf
    out = jax.jit(depends_on)(tree, source)
    for key in tree:
        a, b = np.asarray(tree[key]), np.asarray(out[key])
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a),
                                                                       np.signbit(b)), key
    eager = depends_on(tree, source)
    assert eager["w"] is tree["w"] and eager["i"] is tree["i"] and eager["b"] is tree["b"]
    assert jax.typeof(out["f"]).weak_type is False and jax.typeof(out["w"]).weak_type is True

    # forward mode: a NaN tangent of the source gives the tied leaves exactly zero tangents
    def tied(p):
        return depends_on(tree, {"p": p})

    _, dot = jax.jvp(tied, (jnp.float32(3.0),), (jnp.float32(np.nan),))
    np.testing.assert_array_equal(np.asarray(dot["f"]), np.zeros(4, np.float32))
    np.testing.assert_array_equal(np.asarray(dot["n"]), np.zeros(3, np.float32))

    # reverse mode through a scan whose carry starts constant: the gradient of the untied loop
    def loop(p, tie):
        c0 = (jnp.zeros(()), jnp.ones(()))
        if tie:
            c0 = depends_on(c0, {"p": p})

        def body(c, _):
            return (c[0] + p * c[1], c[1] * jnp.cos(c[0])), None

        return jnp.sum(jnp.stack(jax.lax.scan(body, c0, None, length=5)[0]))

    g_plain, g_tied = (jax.grad(loop)(jnp.float32(0.7), tie) for tie in (False, True))
    assert g_plain == g_tied and np.isfinite(g_plain) and g_plain != 0


AS_FLOAT_VALUES = [
    1.5, 3, True, 1e-45, float("nan"), np.float64(2.2), np.int32(7), np.arange(5.0),
    np.arange(3, dtype=np.int32), np.zeros((2, 3), np.float32), [1.0, 2.0], [[1, 2], [3, 4.5]],
    (0.1,), [], jnp.arange(3.0), [jnp.float32(1.0), 2.0],
    None, "abc", [1.0, None], np.array([1, None], dtype=object),  # errors, as jnp's
]  # fmt: skip


@pytest.mark.parametrize("float64", [False, True])
def test_as_float_is_jnp_asarray_with_dtype_float(float64):
    """`as_float(x)` against `jnp.asarray(x, dtype=float)` itself: the same dtype, weak type,
    shape, placement and bits, or the same exception type."""

    def outcome(f, v):
        try:
            r = f(v)
        except Exception as exc:  # noqa: BLE001 -- the exception type is what is compared
            return type(exc)
        return r.dtype, r.weak_type, r.shape, r.committed, np.asarray(r).tobytes()

    with jax.enable_x64(float64):
        for v in AS_FLOAT_VALUES:
            assert outcome(as_float, v) == outcome(lambda v: jnp.asarray(v, dtype=float), v), v


def test_as_float_of_host_values_compiles_nothing():
    """A float64 host value of a shape not seen before is converted without a device program
    (`as_float`'s docstring: `jnp.asarray(x, dtype=float)` compiles one per new shape)."""
    compiled = []

    def count(event, duration, **kw):
        if event.endswith("backend_compile_duration"):
            compiled.append(event)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        for v in (np.linspace(0.0, 1.0, 23), [[0.5] * 29] * 2, 0.25, np.float64(-3.5)):
            jax.block_until_ready(as_float(v))
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert compiled == []
