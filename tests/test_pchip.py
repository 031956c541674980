"""The tire's hand-written PCHIP (`tire.pchip`) against interpax and SciPy (the references the
tire model was specified with, TVS_SPEC 4: C(F_z) is a PCHIP spline)."""

from __future__ import annotations

import interpax
import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import PchipInterpolator

from tvsjax import tire


def test_pchip_matches_interpax_and_scipy(x64):
    tp = tire.TireParams.per22()
    fz = jnp.linspace(-100.0, 1500.0, 4001)
    ref_scipy = PchipInterpolator(np.asarray(tp.c_fz), np.asarray(tp.c_val))(
        np.clip(np.asarray(fz), 1.0, 1324.40)
    )
    got = np.asarray(tire.cornering_stiffness(tp, fz))
    np.testing.assert_allclose(got, ref_scipy, rtol=1e-12, atol=1e-9)
    # the controller's yaw-rate limit table (TVS_SPEC 6): flat pieces, a local maximum and
    # extrapolation beyond both ends, where interpax and the end cubics agree
    v = jnp.asarray([0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 25.0, 31.0])
    r = jnp.asarray([1.34, 1.34, 1.34, 1.66, 1.14, 1.24, 0.754, 0.849, 0.85, 0.85])
    q = jnp.linspace(-3.0, 35.0, 1201)
    ref = interpax.interp1d(q, v, r, method="monotonic", extrap=True)
    np.testing.assert_allclose(tire.pchip(q, v, r), ref, rtol=0, atol=1e-12)
    # gradients with respect to the knot values (tunable leaves) agree too
    fzc = jnp.clip(fz, 1.0, tp.c_fz[-1])
    g = jax.grad(lambda c: jnp.sum(tire.pchip(fzc, tp.c_fz, c)))(tp.c_val)
    g_ref = jax.grad(
        lambda c: jnp.sum(interpax.interp1d(fzc, tp.c_fz, c, method="monotonic", extrap=True))
    )(tp.c_val)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-8)
    # two knots: the straight line
    np.testing.assert_allclose(
        tire.pchip(jnp.asarray([0.0, 0.5, 2.0]), jnp.asarray([0.0, 1.0]), jnp.asarray([1.0, 3.0])),
        [1.0, 2.0, 5.0],
    )


def test_forces_at_fits_equal_tire_forces():
    tp = tire.TireParams.per22()
    key = jax.random.key(0)
    fz = jax.random.uniform(key, (256,), minval=-50.0, maxval=1400.0)
    alpha = jax.random.uniform(jax.random.fold_in(key, 1), (256,), minval=-0.3, maxval=0.3)
    slip = jax.random.uniform(jax.random.fold_in(key, 2), (256,), minval=-0.5, maxval=0.5)
    a = tire.tire_forces(tp, fz, alpha, slip, 0.7)
    b = tire.forces_at(tire.load_fits(tp, fz, 0.7), alpha, slip)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
