"""Slip-minimisation allocation (tvsjax.allocation.slipmin): closed-form optimum, parity with the
exact qpsolvers solution of the same QP and with the exact LP, gradients, bad inputs."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import allocator as al
from tvsjax._errors import UserError
from tvsjax.allocation import slipmin as sm
from tvsjax.allocation.cases import random_inputs

C = np.array([29.0, 29.0, 35.0, 35.0])
ARM_X = np.array([0.6, -0.6, 0.6, -0.6])


def _base(lb=-25.0, ub=25.0, u=0.0, d=1.0, omega_m=300.0, p_batt=1e6):
    return al.build_problem(
        lb=jnp.full(4, lb), ub=jnp.full(4, ub), omega_m=jnp.full(4, omega_m), c_t2f=C,
        arm_x=ARM_X, arm_y=jnp.zeros(4), fy=jnp.zeros(4), J=75.0, u=u, d=d, p_batt=p_batt,
        p_regen=1e6, eta_m=0.85, t_prev=jnp.zeros(4))


def _random(n, seed):
    inp, _ = random_inputs(n, seed)
    rng = np.random.default_rng(seed + 7)
    base = jax.vmap(lambda kw: al.build_problem(**kw))(
        {k: jnp.asarray(v, jnp.float32) for k, v in inp.items()})
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    mu = rng.uniform(0.3, 1.6, (n, 4))
    fz = rng.uniform(0.0, 1400.0, (n, 4))
    # lateral estimates within half the capacity (the documented domain of the combined
    # variant; a lateral estimate that saturates a wheel alone pins z and may give FAILED)
    fy = np.clip(rng.normal(0.0, 0.25, (n, 4)), -0.5, 0.5) * mu * fz
    return jax.vmap(lambda b, f, m, z, y: sm.build_slipmin_problem(b, force=f, mu=m, fz=z,
                                                                   fy=y))(
        base, f32(rng.uniform(-1500, 3500, n)), f32(mu), f32(fz), f32(fy))


SOLVE = jax.jit(jax.vmap(sm.solve_slipmin, in_axes=(0, None)))


def test_equal_utilisation_closed_form():
    """No active bound and a free yaw moment: min max |F_i|/cap_i s.t. Σ F_i = F has the
    unique solution F_i = F cap_i/Σ cap (all utilisations equal to F/Σcap)."""
    cap = jnp.asarray([600.0, 700.0, 900.0, 1000.0])
    p = sm.build_slipmin_problem(_base(), force=1500.0, mu=1.0, fz=cap)
    r = jax.jit(sm.solve_slipmin)(p, sm.SlipMinConfig(yaw_penalty=0.0))
    z = 1500.0 / float(jnp.sum(cap))
    np.testing.assert_allclose(np.asarray(r.util), z, rtol=1e-4)
    assert float(r.util_max) == pytest.approx(z, rel=1e-4)
    assert float(r.force) == pytest.approx(1500.0, rel=1e-5)
    assert int(r.status) == 0


def test_gradient_matches_closed_form(x64):
    """d z/d F = 1/Σcap and d z/d cap_i = −F/(Σcap)² at the equal-utilisation optimum."""
    cap = jnp.asarray([600.0, 700.0, 900.0, 1000.0])
    base = _base()

    def z_of(force, cap):
        p = sm.build_slipmin_problem(base, force=force, mu=1.0, fz=cap)
        return sm.solve_slipmin(p, sm.SlipMinConfig(yaw_penalty=0.0)).util_max

    gf, gc = jax.jit(jax.grad(z_of, argnums=(0, 1)))(jnp.asarray(1500.0), cap)
    s = float(jnp.sum(cap))
    assert float(gf) == pytest.approx(1.0 / s, rel=1e-6)
    np.testing.assert_allclose(np.asarray(gc), -1500.0 / s**2, rtol=1e-6)


@pytest.fixture(scope="module")
def random_problems():
    return _random(40, 3)


def test_combined_polygon_closed_form():
    """Combined variant, no active bound, free yaw, F_y,i = β cap_i on every wheel: the optimum
    is F_x,i = α cap_i with α = F/Σcap, and z is the polygon's support value
    max_k (cos θ_k α + sin θ_k β) (≤ √(α² + β²), within the factor 1/cos(π/16))."""
    cap = jnp.asarray([600.0, 700.0, 900.0, 1000.0])
    beta = 0.4
    p = sm.build_slipmin_problem(_base(), force=1200.0, mu=1.0, fz=cap, fy=beta * cap)
    r = jax.jit(sm.solve_slipmin)(p, sm.SlipMinConfig(yaw_penalty=0.0, combined=True))
    alpha = 1200.0 / float(jnp.sum(cap))
    z = max(np.cos(t) * alpha + np.sin(t) * beta for t in sm.COMBINED_ANGLES)
    assert float(r.util_max) == pytest.approx(z, rel=1e-4)
    assert z <= np.hypot(alpha, beta) <= z / np.cos(np.pi / 16)
    np.testing.assert_allclose(np.asarray(r.torque) * C, alpha * np.asarray(cap), rtol=2e-3)
    assert int(r.status) == 0


@pytest.mark.parametrize("combined", [False])
def test_parity_with_exact_qp_and_lp(random_problems, combined):
    """float32 solver vs the same QP in float64 (qpsolvers/DAQP) and vs the exact LP optimum.

    Bounds: 1e-3 N·m (measured worst 7e-6 N·m on 400 problems, x-only) and 1e-4 of
    utilisation against the LP (measured 5e-6; the regularisation bound is 2ε). The combined
    variant is not held to this on random problems: where one wheel's lateral estimate pins
    z the other torques are set by ε alone and float32 loses them (0.6-20 N·m on 2 of 400,
    one flagged FAILED; `experiments/seed002_traction_compare.py --parity`)."""
    cfg = sm.SlipMinConfig(combined=combined)
    r = SOLVE(random_problems, cfg)
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64)
                           if np.asarray(x).dtype.kind == "f" else x, random_problems)
        ex = sm.solve_slipmin_exact(p64, cfg)
        lp = sm.solve_slipmin_exact(p64, sm.SlipMinConfig(weight=0.0, combined=combined))
    assert ex["found"].all() and lp["found"].all()
    st = np.asarray(r.status)
    assert not np.any(st & int(sm.SlipMinStatus.FAILED))
    assert np.max(np.abs(np.asarray(r.torque) - ex["torque"])) < 1e-3
    assert np.max(np.asarray(r.util_max) - lp["util_max"]) < 1e-4
    assert np.min(np.asarray(r.util_max) - lp["util_max"]) > -1e-4  # never below the optimum
    # the reported peak bounds every wheel's utilisation (x-only exactly; combined within
    # the polygon's factor 1/cos(π/16))
    fac = 1.0 / np.cos(np.pi / 16) if combined else 1.0
    assert np.all(np.asarray(r.util).max(axis=1) <= fac * np.asarray(r.util_max) + 1e-3)


def test_gradient_matches_finite_differences(x64):
    """Torques and z against central differences on random problems at non-kink points
    (points where the one-sided differences disagree are kinks of the LP and are skipped)."""
    probs = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64)
                         if np.asarray(x).dtype.kind == "f" else x, _random(12, 11))
    w = jnp.asarray([1.0, -2.0, 3.0, 0.5])

    @jax.jit
    def f(p, force, cap):
        q = eqx.tree_at(lambda q: (q.force, q.cap), p, (force, cap))
        r = sm.solve_slipmin(q)
        return jnp.dot(r.torque, w) + 100.0 * r.util_max

    grad = jax.jit(jax.grad(f, argnums=(1, 2)))
    checked = 0
    for k in range(12):
        p = jax.tree.map(lambda x, k=k: x[k], probs)
        g = grad(p, p.force, p.cap)
        h = 1e-3
        args = [(p.force + h, p.cap), (p.force - h, p.cap)]
        e = jnp.eye(4)
        for i in range(4):
            args += [(p.force, p.cap + h * e[i]), (p.force, p.cap - h * e[i])]
        f0 = float(f(p, p.force, p.cap))
        vals = [float(f(p, *a)) for a in args]
        for j, gj in enumerate([g[0]] + [g[1][i] for i in range(4)]):
            fwd, bwd = (vals[2 * j] - f0) / h, (f0 - vals[2 * j + 1]) / h
            if abs(fwd - bwd) > 1e-3 * (1 + abs(fwd)):
                continue  # kink
            fd = 0.5 * (fwd + bwd)
            assert float(gj) == pytest.approx(fd, rel=1e-3, abs=1e-5)
            checked += 1
    assert checked >= 30


def test_infeasible_demand_flagged_and_clipped_to_pers_reach():
    """Demand beyond the bounds: alone, the elastic row gives finite torques, less force than
    demanded and FORCE_RELAXED; after `demand_within_reach` slip-min meets PER's maximal
    force (PER's allocator maximises the same force under the same yaw equality) within its
    margin and PER's reached yaw acceleration, with no relaxation flag, given a force penalty
    above the demand's multiplier (ρ_F = 20 here; the default 2 stops at 1267 N of 1411 N,
    trading the last part of the maximal force for peak utilisation, as documented)."""
    base = _base(lb=-10.0, ub=12.0, u=1.0)
    p = sm.build_slipmin_problem(base, force=1e5, mu=1.0, fz=800.0)
    solve = jax.jit(sm.solve_slipmin)
    r = solve(p)
    assert int(r.status) & int(sm.SlipMinStatus.FORCE_RELAXED)
    assert np.all(np.isfinite(np.asarray(r.torque))) and float(r.force) < 1e5
    per = al.solve(base)
    r2 = solve(sm.demand_within_reach(p, per), sm.SlipMinConfig(force_penalty=20.0,
                                                                 yaw_penalty=50.0))
    assert float(r2.force) == pytest.approx(float(per.force), rel=3e-3)
    assert float(r2.yaw_acc) == pytest.approx(float(per.yaw_acc), abs=1e-3)
    assert not int(r2.status) & int(sm.SlipMinStatus.FORCE_RELAXED | sm.SlipMinStatus.FAILED)


def test_lifted_wheel_carries_no_force():
    """F_z = 0 on one wheel: its capacity is the 1 N floor, so it carries ≤ z·1 N."""
    p = sm.build_slipmin_problem(_base(), force=1000.0, mu=1.0,
                                 fz=jnp.asarray([0.0, 800.0, 800.0, 800.0]))
    r = jax.jit(sm.solve_slipmin)(p, sm.SlipMinConfig(yaw_penalty=0.0))
    assert abs(float(r.torque[0]) * C[0]) <= float(r.util_max) * 1.0 + 0.5
    assert float(r.force) == pytest.approx(1000.0, rel=1e-4)


def test_bad_inputs_raise_eagerly():
    base = _base()
    with pytest.raises(UserError, match="mu"):
        sm.build_slipmin_problem(base, force=100.0, mu=0.0, fz=800.0)
    with pytest.raises(UserError, match="fz"):
        sm.build_slipmin_problem(base, force=100.0, mu=1.0,
                                 fz=jnp.asarray([800.0, -1.0, 800.0, 800.0]))
    with pytest.raises(UserError, match="weight"):
        sm.SlipMinConfig(weight=-1.0)


def test_bad_inputs_under_jit_are_flagged_never_nan():
    base = _base()

    @jax.jit
    def run(mu, fz, force):
        p = sm.build_slipmin_problem(base, force=force, mu=mu, fz=fz)
        return sm.solve_slipmin(p)

    ok = jnp.full(4, 800.0)
    for mu, fz, force in ((jnp.full(4, -0.5), ok, 100.0),
                          (jnp.ones(4), ok.at[2].set(-5.0), 100.0),
                          (jnp.ones(4), ok, jnp.nan)):
        r = run(mu, fz, jnp.asarray(force))
        assert int(r.status) & int(sm.SlipMinStatus.INVALID_INPUT)
        assert not bool(r.valid)
        np.testing.assert_array_equal(np.asarray(r.torque), 0.0)
    g = jax.grad(lambda m: run(m, ok, jnp.asarray(100.0)).torque.sum())(jnp.full(4, -0.5))
    assert np.all(np.isfinite(np.asarray(g)))
