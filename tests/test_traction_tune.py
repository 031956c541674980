"""The SRC tuning hook (tvsjax.traction.tune, issue 15 item 5): parameter mapping and input
checks (cheap), the closed-loop gradient against central differences in float64, and a short
optax tuning that improves the held-out objective under the exact allocator (slow)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax._errors import UserError
from tvsjax.traction import tune as T


def test_theta_round_trip_and_bad_inputs():
    b = T.launch_batch(T.SRCLaunch(mu=(0.5, 0.4)))
    th = T.src_theta(b, tune_target=True)
    np.testing.assert_allclose(np.exp(np.asarray(th)), [60.0, 600.0, 0.1], rtol=1e-6)
    b2 = T.with_src_theta(b, jnp.log(jnp.asarray([30.0, 300.0, 0.12])))
    np.testing.assert_allclose(np.asarray(b2.traction.src.k_p), [30.0, 30.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(b2.traction.src.target), [0.12, 0.12], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(b2.manoeuvre.mu_road)[:, 0], [0.5, 0.4])
    with pytest.raises(UserError, match="SRCLaunch.mu"):
        T.SRCLaunch(mu=(0.0,))
    with pytest.raises(UserError, match="SRCLaunch.duration"):
        T.SRCLaunch(duration=0.0)
    with pytest.raises(UserError, match="steps must be >= 1"):
        T.tune_src(steps=0)
    with pytest.raises(UserError, match="heldout_mu"):
        T.tune_src(heldout_mu=(3.0,))


@pytest.mark.slow
def test_gradient_matches_central_differences_on_a_rolling_launch(x64):
    """float64, 3 m/s launch at μ × 0.5, 0.3 s: AD of J(θ) against central differences at
    h = 1e-4 per unit ln gain. Tolerance 1e-6 relative: float64 rounding of J (≈ 3 m) gives
    ≈ 2e-16·3/1e-4 ≈ 7e-12 absolute and the O(h²) truncation was measured at ≈ 1e-9 relative
    (FD at h = 1e-3 and 1e-4 agree to that); from rest the same check fails by orders of
    magnitude because J is rough there (module docstring of tvsjax.traction.tune)."""
    dur = 0.3
    b = T.launch_batch(T.SRCLaunch(v0=3.0, duration=dur, mu=(0.5,)))
    th = T.src_theta(b)
    assert th.dtype == jnp.float64
    f = jax.jit(lambda t: T.objective(t, b, dur))
    _, g = jax.jit(jax.value_and_grad(lambda t: T.objective(t, b, dur)))(th)
    h = 1e-4
    fd = np.asarray([(f(th + h * e) - f(th - h * e)) / (2 * h) for e in jnp.eye(2)])
    g = np.asarray(g)
    assert np.all(np.abs(g) > 1e-5)  # a real gradient, not zero
    np.testing.assert_allclose(g, fd, rtol=1e-6)


@pytest.mark.slow
def test_tuning_improves_the_heldout_launch_under_the_exact_allocator():
    """Three Adam steps on the μ × 0.5 launch (0.3 s from 3 m/s); the best iterate is
    re-simulated on μ × 0.4 with PER's LP solved exactly (not the differentiable allocator
    the gradient came from): it must cover more distance than the hand-set gains there, and
    the training objective must not get worse (best iterate kept)."""
    r = T.tune_src(T.SRCLaunch(v0=3.0, duration=0.3, mu=(0.5,)), heldout_mu=(0.4,), steps=3)
    assert r.train_after <= r.train_before
    assert r.heldout_after < r.heldout_before and r.improved
    assert r.gains != r.gains0
