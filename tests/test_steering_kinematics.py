"""Steering model (TVS_SPEC 2) and wheel kinematics (TVS_SPEC 3)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import kinematics, steering

SP = steering.SteeringParams.per22
G = kinematics.Geometry.per22
R_EFF = 0.2228169  # TVS_SPEC 1


def test_steering_check_values(x64):
    # TVS_SPEC 2: ϑ = +90° gives x = 21.99 mm, θ_r = 13.39°, θ_l = 16.85° (reverse Ackermann).
    sw = math.radians(90.0)
    assert float(steering.rack_displacement(SP(), sw)) == pytest.approx(21.99, abs=5e-3)
    tl, tr = steering.tire_angles(SP(), sw)
    assert math.degrees(float(tr)) == pytest.approx(13.39, abs=5e-3)
    assert math.degrees(float(tl)) == pytest.approx(16.85, abs=5e-3)


def test_steering_mirror_symmetry(x64):
    # θ_l(x) = −θ_r(−x): steering left mirrors steering right.
    sw = jnp.linspace(-2.0, 2.0, 41)
    tl, tr = steering.tire_angles(SP(), sw)
    tlm, trm = steering.tire_angles(SP(), -sw)
    np.testing.assert_allclose(tl, -trm, atol=1e-12)
    np.testing.assert_allclose(tr, -tlm, atol=1e-12)
    ws = steering.wheel_steer(SP(), sw)
    assert ws.shape == (41, 4) and np.all(ws[:, 2:] == 0)


def literal_12_equations(vx, vy, r, theta_l, theta_r, omega):
    """TVS_SPEC 3 as written (valid away from standstill)."""
    lf, lr, sf, sr = 0.7922471, 0.7828529, 0.647895, 0.62102
    vix = np.array([vx + sf * r, vx - sf * r, vx + sr * r, vx - sr * r])
    viy = np.array([vy + lf * r, vy + lf * r, vy - lr * r, vy - lr * r])
    theta = np.array([theta_l, theta_r, 0.0, 0.0])
    alpha = theta - np.arctan2(viy, vix)
    v = np.hypot(vix, viy)
    slip = R_EFF * np.asarray(omega) / (v * np.cos(alpha)) - 1
    return vix, viy, alpha, slip


@pytest.mark.parametrize(
    "state",
    [
        (10.0, 0.3, 0.4, 0.05, 0.04, [45.0, 44.0, 46.0, 47.0]),
        (25.0, -0.8, -1.1, -0.08, -0.1, [110.0, 115.0, 111.0, 118.0]),
        (1.0, 0.05, 0.2, 0.2, 0.17, [4.0, 5.0, 4.5, 4.4]),  # 1 m/s: regularisation inactive
    ],
)
def test_kinematics_match_spec_equations(x64, state):
    vx, vy, r, tl, tr, om = state
    steer = jnp.asarray([tl, tr, 0.0, 0.0])
    vix, viy = kinematics.contact_velocities(G(), vx, vy, r)
    w = kinematics.wheel_slip(G(), vx, vy, r, steer, jnp.asarray(om), R_EFF)
    rvx, rvy, ra, rs = literal_12_equations(vx, vy, r, tl, tr, om)
    np.testing.assert_allclose(vix, rvx, rtol=1e-12)
    np.testing.assert_allclose(viy, rvy, rtol=1e-12)
    np.testing.assert_allclose(w.alpha, ra, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(w.slip, rs, rtol=1e-10, atol=1e-12)


def test_pure_rolling_and_straight_line(x64):
    vx = 12.0
    w = kinematics.wheel_slip(G(), vx, 0.0, 0.0, jnp.zeros(4), jnp.full(4, vx / R_EFF), R_EFF)
    np.testing.assert_allclose(w.slip, 0.0, atol=1e-12)
    np.testing.assert_allclose(w.alpha, 0.0, atol=1e-12)


def test_positive_lateral_velocity_gives_negative_slip_angle(x64):
    # Car sliding to the right (V_y > 0): tire forces push left, F_y < 0, so α < 0.
    w = kinematics.wheel_slip(G(), 10.0, 1.0, 0.0, jnp.zeros(4), jnp.full(4, 10.0 / R_EFF), R_EFF)
    assert np.all(np.asarray(w.alpha) < 0)


def test_standstill_is_finite_with_finite_gradients(x64):
    def f(x):
        w = kinematics.wheel_slip(
            G(), x[0], x[1], x[2], jnp.full(4, x[3]), jnp.full(4, x[4]), R_EFF
        )
        return jnp.sum(w.alpha) + jnp.sum(w.slip)

    for x in ([0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.1, 2.0], [0.2, -0.1, 0.05, 0.0, 0.0]):
        x = jnp.asarray(x)
        assert np.isfinite(float(f(x)))
        assert np.all(np.isfinite(np.asarray(jax.grad(f)(x))))
    # at rest with a still wheel both slips are exactly zero
    w = kinematics.wheel_slip(G(), 0.0, 0.0, 0.0, jnp.zeros(4), jnp.zeros(4), R_EFF)
    assert np.all(np.asarray(w.slip) == 0) and np.all(np.asarray(w.alpha) == 0)


def test_regularisation_continuous_at_v0(x64):
    # smooth_abs is C¹ at v0: slip ratio is continuous with a continuous derivative in v_x.
    v0 = kinematics.V_REG
    s = lambda vx: kinematics.wheel_slip(G(), vx, 0.0, 0.0, jnp.zeros(4), jnp.full(4, 3.0), R_EFF)
    lo, hi = v0 - 1e-7, v0 + 1e-7
    assert float(s(lo).slip[0]) == pytest.approx(float(s(hi).slip[0]), rel=1e-5)
    g = lambda vx: jax.grad(lambda v: s(v).slip[0])(vx)
    assert float(g(lo)) == pytest.approx(float(g(hi)), rel=1e-5)
