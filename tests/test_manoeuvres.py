"""The manoeuvre tables' lookups inside the loop (`manoeuvres.target_speed_at`, `pedal_at`)
against the operations they replace: `jnp.interp` and `jnp.searchsorted`'s default search,
bit for bit in values and derivatives (`manoeuvres._interp` changes only how the cell is found).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import manoeuvres as man


def _knots(rng, n):
    xp = np.sort(rng.uniform(0.0, 10.0, n)).astype(np.float32)
    xp[3] = xp[2]  # a repeated knot (a step in a table), where jnp.interp guards dx = 0
    return xp, rng.normal(size=n).astype(np.float32)


def test_interp_is_jnp_interp_bit_for_bit():
    rng = np.random.default_rng(5)
    for n in (man.N_SPEED, man.N_STEER):
        xp, fp = _knots(rng, n)
        # inside, exactly at every knot, before the first and after the last
        x = np.concatenate([rng.uniform(-1.0, 11.0, 2000), xp, [xp[0] - 1.0, xp[-1] + 1.0]])
        x = x.astype(np.float32)
        ours = jax.jit(jax.vmap(lambda t, xp=xp, fp=fp: man._interp(t, xp, fp)))(x)
        ref = jax.jit(jax.vmap(lambda t, xp=xp, fp=fp: jnp.interp(t, xp, fp)))(x)
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))

        def grads(f, xp=xp, x=x, fp=fp):
            return jax.jit(jax.vmap(jax.grad(lambda t, v: f(t, xp, v), argnums=(0, 1)),
                                    in_axes=(0, None)))(x, fp)

        for a, b in zip(grads(man._interp), grads(jnp.interp), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_table_lookups_match_the_default_search():
    """`target_speed_at` and `pedal_at` on a built manoeuvre (the acceleration run, whose
    pedal override and speed tables are in use) at times through and beyond its tables."""
    m = man.acceleration()
    t = jnp.linspace(-1.0, 2.0 * float(jnp.max(m.speed_t)) + 1.0, 4001)
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(lambda q: man.target_speed_at(m, q))(t)),
        np.asarray(jax.vmap(lambda q: jnp.interp(q, m.speed_t, m.speed_v))(t)))
    idx = jnp.clip(jnp.searchsorted(m.pedal_t, t, side="right") - 1, 0, man.N_SPEED - 1)
    value, weight = jax.vmap(lambda q: man.pedal_at(m, q))(t)
    np.testing.assert_array_equal(np.asarray(value), np.asarray(m.pedal_v[idx]))
    np.testing.assert_array_equal(
        np.asarray(weight), np.asarray(jnp.where(t >= m.pedal_t[0], m.pedal_w[idx], 0.0)))
    assert float(jnp.max(weight)) > 0.0  # the override is in use somewhere on the interval
