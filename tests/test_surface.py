"""Road surfaces in the plant: the plant's normalised cornering stiffness follows the surface.

The reference values are computed here independently of the code under test: the small-slip
limit of the Radt model, F_y → R'(0)·C(F_z)·tan α (TVS_SPEC 4), with R'(0) = ab + cd from the
spec's constants and C(F_z) from scipy's PCHIP through the spec's knots, times the surface's
stiffness scale from the table in `tvsjax/surface.py` (values typed here).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from tvsjax import dynamics as dyn
from tvsjax import tire as tr
from tvsjax._errors import UserError
from tvsjax.steering import SteeringParams
from tvsjax.surface import N_PATCHES, PRESETS, Surface, road_scales

R0 = 1.14 * -0.03291 + -1.14 * -1.027  # R'(0) = ab + cd, TVS_SPEC 4
C_SPLINE = PchipInterpolator(
    [0.0, 204.13, 427.04, 668.1, 895.72, 1124.40, 1324.40],
    [0.0, 13757.41, 21278.97, 26666.02, 30253.47, 30313.18, 30313.18],
)
STIFFNESS = {"dry": 1.0, "wet": 0.90, "packed_snow": 0.21, "ice": 0.12}  # surface.py table
VY = 2e-4  # m/s sideways at 15 m/s: α ≈ 1.3e-5 rad, deep in the linear range


def _plant(surface):
    # no static toe (S4 = 0), so every wheel's slip angle is the small kinematic one
    steer = SteeringParams(coef=(7e-5, -0.0038, 0.6536, 0.0))
    return dyn.PlantParams.per22(surface=surface, steering=steer, cla=0.0)


def _measure(plant, x=0.0, y=0.0):
    """Per-wheel F_y/(F_z·tan α) [1/rad] from one very short plant step (float64)."""
    st = dyn.PlantState.initial(15.0, params=plant, vy0=VY)
    st = eqx.tree_at(lambda s: (s.x, s.y), st, (jnp.asarray(x), jnp.asarray(y)))
    _, out = dyn.step(plant, st, dyn.PlantInput(), 1e-7)
    return out.fy / (out.fz * jnp.tan(out.alpha)), out.fz


@pytest.fixture(scope="module")
def measured():
    """All measurements in one float64 batch: the four presets, a custom surface, split-μ,
    and a μ step with the car before, on and after the edge."""
    with jax.enable_x64(True):
        step_x = 50.0
        cases = {k: (Surface.preset(k), 0.0) for k in PRESETS}
        cases["custom"] = (Surface.preset((0.5, 0.4)), 0.0)
        cases["split"] = (Surface.split("dry", "packed_snow"), 0.0)
        cases["none"] = (None, 0.0)
        mu_step = Surface.mu_step("dry", "ice", x_step=step_x)
        cases["before"] = (mu_step, step_x - 5.0)
        cases["after"] = (mu_step, step_x + 5.0)
        # the rear axle exactly on the edge (half coverage), the front 1.57 m past it
        lr = float(dyn.PlantParams.per22().geometry.lr)
        cases["rear_on_edge"] = (mu_step, step_x + lr)
        # one compiled call for every case (the default surface is `Surface.uniform()`)
        names = list(cases)
        plants = jax.tree.map(lambda *p: jnp.stack(p), *[_plant(cases[k][0]) for k in names])
        xs = jnp.asarray([cases[k][1] for k in names])
        c, fz = jax.jit(jax.vmap(_measure))(plants, xs)
        return {k: (np.asarray(c[i]), np.asarray(fz[i])) for i, k in enumerate(names)}


def _expected(fz, scale):
    return R0 * C_SPLINE(fz) / fz * np.asarray(scale)


@pytest.mark.parametrize("kind", sorted(PRESETS))
def test_preset_normalised_cornering_stiffness(measured, kind):
    c, fz = measured[kind]
    np.testing.assert_allclose(c, _expected(fz, STIFFNESS[kind]), rtol=1e-3)


def test_custom_split_and_default(measured):
    c, fz = measured["custom"]
    np.testing.assert_allclose(c, _expected(fz, 0.4), rtol=1e-3)
    c, fz = measured["split"]  # left wheels (FL, RL) dry, right (FR, RR) packed snow
    np.testing.assert_allclose(c, _expected(fz, [1.0, 0.21, 1.0, 0.21]), rtol=1e-3)
    # the default plant's surface is dry
    np.testing.assert_allclose(measured["none"][0], measured["dry"][0], rtol=1e-12)


def test_mu_step_by_position(measured):
    c, fz = measured["before"]
    np.testing.assert_allclose(c, _expected(fz, 1.0), rtol=1e-3)
    c, fz = measured["after"]
    np.testing.assert_allclose(c, _expected(fz, 0.12), rtol=1e-3)
    c, fz = measured["rear_on_edge"]  # front on ice; rear half covered (smoothstep(1/2) = 1/2)
    np.testing.assert_allclose(c, _expected(fz, [0.12, 0.12, 0.56, 0.56]), rtol=1e-3)


def test_snow_to_dry_ratio_is_the_seeds(measured):
    """Seed 003 Figs 9/14: C0 ≈ 2.5 on packed snow vs ≈ 12 on dry asphalt (ratio 0.208)."""
    ratio = measured["packed_snow"][0] / measured["dry"][0]
    np.testing.assert_allclose(ratio, 2.5 / 12.0, rtol=0.01)


def test_stiffness_scale_is_a_slip_scale(x64):
    """One scale on C and k_x equals the unscaled tire at slips (λ·tan α, λ·S) (surface.py)."""
    p = tr.TireParams.per22()
    fz, alpha, slip, lam = 700.0, jnp.linspace(-0.3, 0.3, 7), 0.04, 0.3
    fx, fy = tr.tire_forces(p, fz, alpha, slip, 0.7, stiffness_scale=lam)
    fx2, fy2 = tr.tire_forces(p, fz, jnp.arctan(lam * jnp.tan(alpha)), lam * slip, 0.7)
    np.testing.assert_allclose(fx, fx2, rtol=1e-10)
    np.testing.assert_allclose(fy, fy2, rtol=1e-10)


def test_friction_scale_reaches_the_tire(x64):
    """The plant passes mu_road × surface friction; the lateral peak scales with it."""
    s = Surface.split("dry", "packed_snow")
    geo = dyn.PlantParams.per22().geometry
    mu, st = road_scales(s, jnp.full(4, 2.0 / 3.0), geo, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(mu, np.array([1.0, 0.35, 1.0, 0.35]) * 2.0 / 3.0)
    np.testing.assert_allclose(st, [1.0, 0.21, 1.0, 0.21])
    assert road_scales(None, 0.5, geo, 0.0, 0.0, 0.0) == (0.5, None)  # no surface model


@pytest.mark.slow  # two plant compiles; the default run's test_dynamics covers the defaults
def test_default_plant_is_bitwise_the_plant_without_surface():
    """The default `Surface.uniform()` changes no number: scales of exactly 1, coverage exactly
    0 (compared with the surface-free path, `surface=None` set after construction)."""
    p = dyn.PlantParams.per22()
    bare = eqx.tree_at(lambda q: q.surface, p, None, is_leaf=lambda x: x is None)
    st = dyn.PlantState.initial(12.0, params=p, vy0=0.3, r0=0.2)
    inp = dyn.PlantInput(steer=0.4, torque=jnp.array([10.0, -5.0, 20.0, 3.0]))
    step = jax.jit(dyn.step)
    a = jax.tree.leaves(step(p, st, inp, 0.015))
    b = jax.tree.leaves(step(bare, st, inp, 0.015))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    p = tr.TireParams.per22()
    alpha = jnp.linspace(0.0, 0.6, 601)
    peak = [float(jnp.max(tr.tire_forces(p, 700.0, alpha, 0.0, m, stiffness_scale=k)[1]))
            for m, k in ((2 / 3, 1.0), (2 / 3 * 0.35, 0.21))]  # fmt: skip
    np.testing.assert_allclose(peak[1] / peak[0], 0.35, rtol=2e-3)  # peak = μ·F_z·R(k*)


def test_patch_gradient_and_batch(x64):
    """Surfaces stack into a batch; the coverage is differentiable in the patch boundary."""
    a = Surface.mu_step("dry", "packed_snow", 10.0)
    b = Surface.split("wet", "ice").with_patch("dry", x_min=0.0, x_max=5.0, y_max=0.0)
    batch = jax.tree.map(lambda *x: jnp.stack(x), a, b)
    geo = dyn.PlantParams.per22().geometry
    mu, _ = jax.vmap(lambda s: road_scales(s, 1.0, geo, 10.0 - geo.lf, 0.0, 0.0))(batch)
    np.testing.assert_allclose(mu[0], [0.675, 0.675, 1.0, 1.0])  # front on the edge
    np.testing.assert_allclose(mu[1], [0.7, 0.12, 0.7, 0.12])  # beyond the dry patch

    def front_mu(x_step):
        s = eqx.tree_at(lambda q: q.patch_box, a, a.patch_box.at[0, 0].set(x_step))
        return road_scales(s, 1.0, geo, 10.0 - geo.lf + 0.03, 0.0, 0.0)[0][0]

    g = jax.grad(front_mu)(10.0)
    assert np.isfinite(g) and g > 0  # moving the step forward keeps the front on dry longer


def test_bad_surfaces():
    with pytest.raises(UserError, match="unknown surface"):
        Surface.preset("gravel")
    with pytest.raises(UserError, match="mu scale"):
        Surface.preset((0.0, 1.0))
    with pytest.raises(UserError, match="x_min < x_max"):
        Surface.uniform().with_patch("ice", x_min=5.0, x_max=1.0)
    s = Surface.uniform()
    for _ in range(N_PATCHES):
        s = s.with_patch("ice", x_min=0.0)
    with pytest.raises(UserError, match="at most"):
        s.with_patch("ice", x_min=0.0)


def test_patches_in_use_is_whether_some_slot_can_cover_a_point():
    """`patches_in_use` is False exactly when every slot's coverage is 0 everywhere: a box
    empty by more than the edge width. The closed form of the C¹ ramp (surface.py, `_ramp`):
    coverage in x is ramp(x − x_min)·ramp(x_max − x), and ramp(u) > 0 only for u > −edge/2,
    so both factors are > 0 somewhere iff x_min − x_max < edge."""
    from tvsjax.surface import coverage, patches_in_use

    for s in (Surface.uniform(), Surface.preset("ice"), Surface.split("wet", "dry")):
        assert not bool(patches_in_use(s))
    step = Surface.mu_step("dry", "ice", 10.0)
    assert bool(patches_in_use(step))
    stack = lambda *ss: jax.tree.map(lambda *x: jnp.stack(x), *ss)  # noqa: E731
    assert not bool(patches_in_use(stack(Surface.uniform(), Surface.split("wet", "ice"))))
    assert bool(patches_in_use(stack(Surface.uniform(), step)))
    gx = jnp.linspace(0.5, 1.5, 2001)
    for gap, in_use in ((0.05, True), (0.2, False)):  # x_min − x_max against edge 0.15
        box = Surface.uniform().patch_box.at[0].set(jnp.array([1.0 + gap, 1.0, -1.0, 1.0]))
        s = eqx.tree_at(lambda q: q.patch_box, Surface.uniform(), box)
        assert bool(patches_in_use(s)) is in_use
        assert bool(jnp.any(coverage(s, gx, jnp.zeros_like(gx))[0] > 0)) is in_use
    bare = Surface.uniform()  # an unused slot with one NaN bound: its coverage is NaN
    nan_box = eqx.tree_at(lambda q: q.patch_box, bare, bare.patch_box.at[1, 0].set(jnp.nan))
    assert bool(jnp.isnan(coverage(nan_box, gx, jnp.zeros_like(gx))[1]).all())
    assert bool(patches_in_use(nan_box))


def test_plant_step_without_patches_is_bitwise_the_same():
    """`dynamics.step(..., patches=False)` on a surface without patches (split-μ: per-wheel
    base scales that differ from 1) gives every output bit for bit: the blend at coverage 0
    returns the base scales exactly."""
    p = _plant(Surface.split("wet", "packed_snow"))
    st = dyn.PlantState.initial(12.0, params=p, vy0=0.3, r0=0.2)
    inp = dyn.PlantInput(steer=0.4, torque=jnp.array([10.0, -5.0, 20.0, 3.0]))
    a = jax.tree.leaves(jax.jit(dyn.step)(p, st, inp, 0.015))
    b = jax.tree.leaves(jax.jit(lambda *x: dyn.step(*x, patches=False))(p, st, inp, 0.015))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))
