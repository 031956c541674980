"""Tire model tests: reference values of TVS_SPEC 4, closed-form limits, an independent
straight-from-the-spec NumPy implementation, and gradient safety at the singular points."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.interpolate import PchipInterpolator

from tvsjax import UserError, tire

P = tire.TireParams.per22


def naive_forces(fz, alpha, slip):
    """TVS_SPEC 4 written literally (NumPy, float64); singular at S = α = 0."""
    fz = np.asarray(fz, float)
    kx = 39.8344 * fz + 813.0780
    mux = np.polyval([1.287e-6, -2.325e-3, 3.797], fz)
    muy = np.polyval([-2.541e-9, 5.279e-6, -3.943e-3, 3.634], fz)
    c = PchipInterpolator(
        [0, 204.13, 427.04, 668.1, 895.72, 1124.40, 1324.40],
        [0, 13757.41, 21278.97, 26666.02, 30253.47, 30313.18, 30313.18],
    )(fz)
    t = np.tan(alpha)
    k = np.hypot(c * t / (muy * fz), kx * slip / (mux * fz))
    r = 1.14 * np.exp(-0.03291 * k) - 1.14 * np.exp(-1.027 * k)
    eta0 = c * mux / (kx * muy)
    eta = np.where(k <= 2 * np.pi, 0.5 * (1 + eta0) - 0.5 * (1 - eta0) * np.cos(k / 2), 1.0)
    den = np.sqrt(slip**2 + eta**2 * t**2)
    return mux * fz * r * slip / den, muy * fz * r * eta * t / den


def test_reference_values_spec_section_4(x64):
    # TVS_SPEC 4, "Reference values of PER's model as written".
    p = P()
    fx, fy = tire.tire_forces(p, 700.0, 0.05, 0.0)
    assert float(fy) == pytest.approx(1062.6, abs=0.05)
    assert float(fx) == 0.0
    fx, fy = tire.tire_forces(p, 700.0, 0.0, 0.02)
    assert float(fx) == pytest.approx(558.9, abs=0.05)
    assert float(fy) == 0.0
    assert float(tire.fx_max(p, 700.0, 0.05)) == pytest.approx(1885.2, abs=0.05)
    assert float(tire.mux(p, 700.0)) == pytest.approx(2.8001, abs=5e-5)
    assert float(tire.muy(p, 700.0)) == pytest.approx(2.5890, abs=5e-5)
    assert float(tire.kx(p, 700.0)) == pytest.approx(28697, abs=0.5)
    assert float(tire.cornering_stiffness(p, 700.0)) == pytest.approx(27291, abs=0.5)


def test_resultant_peak(x64):
    # TVS_SPEC 4: k* = ln(cd/(-ab))/(b - d) = 3.461, R(k*) ≈ 0.985, R(0) = 0.
    p = P()
    assert float(tire.k_peak(p)) == pytest.approx(3.461, abs=5e-4)
    ks = jnp.linspace(0.0, 10.0, 100001)
    r = tire.resultant(p, ks)
    assert float(ks[jnp.argmax(r)]) == pytest.approx(3.461, abs=1e-3)
    assert float(r.max()) == pytest.approx(0.985, abs=5e-4)
    assert float(tire.resultant(p, 0.0)) == 0.0


def test_pchip_matches_scipy(x64):
    p = P()
    fz = np.linspace(0.0, 1324.4, 997)
    ref = PchipInterpolator(np.asarray(p.c_fz), np.asarray(p.c_val))(fz)
    # fits are evaluated at F_z clipped to >= FZ_FLOOR = 1 N, so skip the first newton
    mask = fz >= tire.FZ_FLOOR
    got = np.asarray(tire.cornering_stiffness(p, fz))
    np.testing.assert_allclose(got[mask], ref[mask], rtol=1e-10, atol=1e-7)


def test_matches_literal_spec_equations(x64):
    rng = np.random.default_rng(0)
    n = 4000
    fz = rng.uniform(150.0, 1300.0, n)
    alpha = rng.uniform(-0.4, 0.4, n)
    slip = rng.uniform(-0.6, 0.6, n)
    # include points beyond k = 2π and pure-slip lines
    alpha[:200] = 0.0
    slip[200:400] = 0.0
    slip[400:600] = rng.uniform(1.0, 3.0, 200)
    keep = (np.abs(alpha) > 1e-6) | (np.abs(slip) > 1e-6)
    fx, fy = tire.tire_forces(P(), fz, alpha, slip)
    rx, ry = naive_forces(fz[keep], alpha[keep], slip[keep])
    np.testing.assert_allclose(np.asarray(fx)[keep], rx, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fy)[keep], ry, rtol=1e-9, atol=1e-8)
    k = np.asarray(tire.combined_slip(P(), fz, alpha, slip))
    assert (k > 2 * np.pi).sum() > 50, "test set must cross k = 2π"


def test_odd_and_even_symmetry():
    p = P()
    fz, a, s = 650.0, jnp.linspace(-0.3, 0.3, 13), jnp.linspace(-0.2, 0.2, 13)[:, None]
    fx, fy = tire.tire_forces(p, fz, a, s)
    fxm, fym = tire.tire_forces(p, fz, -a, s)
    np.testing.assert_allclose(fym, -fy, atol=1e-3)
    np.testing.assert_allclose(fxm, fx, atol=1e-3)
    fxs, fys = tire.tire_forces(p, fz, a, -s)
    np.testing.assert_allclose(fxs, -fx, atol=1e-3)
    np.testing.assert_allclose(fys, fy, atol=1e-3)


@pytest.mark.parametrize("fz", [250.0, 700.0, 1100.0])
def test_small_slip_limit(x64, fz):
    # TVS_SPEC 4: F_x -> R'(0)·k_x·S, F_y -> R'(0)·C·tan α with R'(0) = ab + cd.
    p = P()
    a, b, c, d = (float(v) for v in p.r_coef)
    r0 = a * b + c * d
    assert r0 == pytest.approx(1.133, abs=5e-4)
    eps = 1e-9  # R(k)/k = R'(0)(1 - 0.53·k + ...), k ~ 1e-8 here
    fx, _ = tire.tire_forces(p, fz, 0.0, eps)
    _, fy = tire.tire_forces(p, fz, eps, 0.0)
    assert float(fx) / eps == pytest.approx(r0 * float(tire.kx(p, fz)), rel=1e-6)
    assert float(fy) / math.tan(eps) == pytest.approx(
        r0 * float(tire.cornering_stiffness(p, fz)), rel=1e-6
    )
    # the same limit as an exact derivative at the origin
    gx = jax.grad(lambda s: tire.tire_forces(p, fz, 0.0, s)[0])(0.0)
    gy = jax.grad(lambda al: tire.tire_forces(p, fz, al, 0.0)[1])(0.0)
    assert float(gx) == pytest.approx(r0 * float(tire.kx(p, fz)), rel=1e-9)
    assert float(gy) == pytest.approx(r0 * float(tire.cornering_stiffness(p, fz)), rel=1e-9)


def test_fx_max_is_force_at_k_limit(x64):
    # F_xmax is F_x evaluated at the slip S_max where k = k_limit (TVS_SPEC 4).
    p = P()
    for fz, alpha in [(300.0, 0.02), (700.0, 0.05), (1000.0, -0.1)]:
        abar = float(tire.cornering_stiffness(p, fz) * math.tan(alpha) / (tire.muy(p, fz) * fz))
        sbar = math.sqrt(float(tire.k_peak(p)) ** 2 - abar**2)
        smax = sbar * float(tire.mux(p, fz)) * fz / float(tire.kx(p, fz))
        fx, _ = tire.tire_forces(p, fz, alpha, smax)
        assert float(tire.fx_max(p, fz, alpha)) == pytest.approx(float(fx), rel=1e-10)
    # pure longitudinal: F_xmax = μ_x·F_z·R(k*) (closed form); scales with road friction
    fz = 700.0
    peak = float(tire.mux(p, fz) * fz * tire.resultant(p, tire.k_peak(p)))
    assert float(tire.fx_max(p, fz, 0.0)) == pytest.approx(peak, rel=1e-12)
    assert float(tire.fx_max(p, fz, 0.0, mu_road=2 / 3)) == pytest.approx(2 / 3 * peak, rel=1e-12)
    # slip angle so large that |ᾱ| >= k_limit: no longitudinal force left
    assert float(tire.fx_max(p, fz, 0.6)) == 0.0


def test_zero_and_negative_load_give_zero_force():
    p = P()
    for fz in (0.0, -50.0):
        fx, fy = tire.tire_forces(p, fz, 0.1, 0.1)
        assert float(fx) == 0.0 and float(fy) == 0.0
        assert float(tire.fx_max(p, fz, 0.1)) == 0.0


def test_batch_shapes_broadcast():
    p = P()
    fz = jnp.full((3, 1), 600.0)
    fx, fy = tire.tire_forces(p, fz, jnp.zeros((1, 4)) + 0.05, 0.01)
    assert fx.shape == fy.shape == (3, 4)
    assert tire.fx_max(p, fz, jnp.zeros((5, 3, 4))).shape == (5, 3, 4)
    # vmap over parameter sets (car variants)
    ps = jax.tree.map(lambda x: jnp.stack([x, 1.1 * x]), p)
    out = jax.vmap(lambda q: tire.tire_forces(q, 700.0, 0.05, 0.0)[1])(ps)
    assert out.shape == (2,) and float(out[0]) != float(out[1])


SINGULAR = [
    (700.0, 0.0, 0.0),  # α = S = 0 together
    (0.0, 0.05, 0.02),  # zero load (wheel lift)
    (0.0, 0.0, 0.0),
    (-20.0, 0.1, 0.1),  # negative load
    (0.5, 0.01, 0.0),  # below the load floor
    (700.0, 0.0, -5.0),  # large negative slip
    (700.0, 1.4, 3.0),  # large slips
]


@pytest.mark.parametrize("point", SINGULAR)
def test_gradients_finite_at_singular_points(x64, point):
    p = P()

    def f(x, q):
        fx, fy = tire.tire_forces(q, x[0], x[1], x[2])
        return fx + 2.0 * fy + tire.fx_max(q, x[0], x[1])

    x = jnp.asarray(point)
    gx, gp = jax.grad(f, argnums=(0, 1))(x, p)
    assert np.all(np.isfinite(gx))
    for leaf in jax.tree.leaves(gp):
        assert np.all(np.isfinite(leaf))
    assert np.isfinite(float(f(x, p)))


def test_gradient_continuous_across_k_2pi(x64):
    # η switches to 1 at k = 2π; value and slope are continuous there (sin(π) = 0).
    p = P()
    fz = 700.0
    s_at = 2 * math.pi * float(tire.mux(p, fz)) * fz / float(tire.kx(p, fz))  # k = 2π at α = 0.02?
    f = lambda s: tire.tire_forces(p, fz, 0.02, s)[1]
    ks = [float(tire.combined_slip(p, fz, 0.02, s)) for s in (0.95 * s_at, 1.05 * s_at)]
    assert ks[0] < 2 * math.pi < ks[1]
    ss = jnp.linspace(0.95 * s_at, 1.05 * s_at, 2001)
    g = jax.vmap(jax.grad(f))(ss)
    assert np.all(np.isfinite(g))
    assert np.max(np.abs(np.diff(np.asarray(g)))) < 1e-2 * np.max(np.abs(g))


def test_check_grads_float64(x64):
    p = P()
    # PER's last two C knots are equal; PCHIP sets the slope to 0 next to a flat secant, which
    # makes the map (knot values -> curve) non-differentiable exactly there (any perturbation of
    # the last values changes that rule). Check the gradients at a strictly increasing variant.
    p = eqx.tree_at(lambda q: q.c_val, p, p.c_val.at[-1].add(150.0))
    rng = np.random.default_rng(1)
    for _ in range(6):
        x = jnp.asarray([rng.uniform(200, 1200), rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15)])
        forces = lambda x: jnp.stack(tire.tire_forces(p, *x))
        check_grads(forces, (x,), order=1, modes=["fwd", "rev"])
        check_grads(lambda x: tire.fx_max(p, x[0], x[1]), (x,), order=1, modes=["rev"])
        # with respect to every fitted coefficient, as relative changes (the coefficients
        # span 1e-9 .. 3e4, so an absolute finite-difference step fits none of them)
        ones = jax.tree.map(jnp.ones_like, p)
        check_grads(
            lambda th, x=x: jnp.stack(
                tire.tire_forces(jax.tree.map(jnp.multiply, p, th), x[0], x[1], x[2])
            ),
            (ones,),
            order=1,
            modes=["rev"],
            eps=1e-6,
        )


def test_float32_matches_float64():
    rng = np.random.default_rng(2)
    fz = rng.uniform(150, 1300, 500)
    a = rng.uniform(-0.3, 0.3, 500)
    s = rng.uniform(-0.3, 0.3, 500)
    fx32, fy32 = tire.tire_forces(P(), fz, a, s)
    assert fx32.dtype == jnp.float32
    with jax.enable_x64(True):
        fx64, fy64 = tire.tire_forces(P(), fz, a, s)
    scale = 3000.0
    assert np.max(np.abs(np.asarray(fx32) - np.asarray(fx64))) < 1e-4 * scale
    assert np.max(np.abs(np.asarray(fy32) - np.asarray(fy64))) < 1e-4 * scale


def test_params_roundtrip_and_errors(tmp_path):
    p = P()
    path = tmp_path / "tire.json"
    tire.save_params(p, path)
    q = tire.load_params(path)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(q), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    d = p.to_dict()
    d["bogus"] = 1
    with pytest.raises(UserError, match="bogus"):
        tire.TireParams.from_dict(d)
    d = p.to_dict()
    d["c_fz"] = d["c_fz"][::-1]
    with pytest.raises(UserError, match="strictly increasing"):
        tire.TireParams.from_dict(d)
    with pytest.raises(UserError, match="not found"):
        tire.load_params(tmp_path / "missing.json")
    with pytest.raises(UserError, match="kx_coef"):
        tire.TireParams(kx_coef=[1.0], **{k: v for k, v in d.items() if k != "kx_coef"})
