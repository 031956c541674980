"""Closed-loop simulation: physics invariants, batching, failure isolation, gradients.

Each compiled configuration is expensive (~20 s on 2 cores), so the runs are batched into a
few module-level fixtures and several tests read the same results.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend.core import jaxprs_in_params

from tvsjax import manoeuvres as man
from tvsjax import params
from tvsjax import simulate as sim
from tvsjax.controller import Allocation

DUR = 2.5


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _manoeuvres():
    return [
        man.acceleration(duration=DUR),
        man.step_steer(12.0, steer_deg=40.0, t_step=0.5, duration=DUR),
        man.step_steer(12.0, steer_deg=-40.0, t_step=0.5, duration=DUR),
        man.braking(15.0, t_brake=0.5, duration=DUR),
    ]


@pytest.fixture(scope="module")
def batch64():
    """float64 batch of 4 manoeuvres, TV controller, plus the same batch with one broken
    scenario (NaN mass) in place of the left step steer."""
    with jax.enable_x64(True):
        scs = [sim.Scenario.default(m) for m in _manoeuvres()]
        cfg = sim.SimConfig(duration=DUR)
        good = sim.simulate_batch(sim.stack_scenarios(scs), cfg)
        broken = list(scs)
        broken[2] = eqx.tree_at(lambda s: s.plant.mass, scs[2], jnp.asarray(jnp.nan))
        bad = sim.simulate_batch(sim.stack_scenarios(broken), cfg)
        return _np(good), _np(bad)


def _lane(res, i):
    return jax.tree.map(lambda a: a[i], res)


def test_straight_acceleration_has_no_yaw(batch64):
    # float64, so the only asymmetry left is round-off in sums over the four wheels
    res = _lane(batch64[0], 0)
    tr = res.trace
    assert np.max(np.abs(tr.r)) < 1e-10
    assert np.max(np.abs(tr.y)) < 1e-9
    assert np.max(np.abs(tr.vy)) < 1e-10
    np.testing.assert_allclose(tr.torque[:, 0], tr.torque[:, 1], atol=1e-9)
    np.testing.assert_allclose(tr.torque[:, 2], tr.torque[:, 3], atol=1e-9)
    assert tr.vx[-1] > 10.0  # it does accelerate
    assert int(res.status) == 0


def _assert_mirrored(a, b):
    assert np.max(a.r) > 0.3  # it really turns right
    np.testing.assert_allclose(b.r, -a.r, atol=1e-6)
    np.testing.assert_allclose(b.y, -a.y, atol=1e-5)
    np.testing.assert_allclose(b.vx, a.vx, atol=1e-6)
    np.testing.assert_allclose(b.torque[:, [1, 0, 3, 2]], a.torque, atol=1e-4)


def test_mirror_symmetry_tv(batch64):
    good = batch64[0]
    _assert_mirrored(_lane(good, 1).trace, _lane(good, 2).trace)


def test_mirror_symmetry_no_tv():
    with jax.enable_x64(True):
        scs = [sim.Scenario.default(m) for m in _manoeuvres()[1:3]]
        cfg = sim.SimConfig(duration=DUR, allocation=Allocation.EQUAL)
        res = _np(sim.simulate_batch(sim.stack_scenarios(scs), cfg))
    _assert_mirrored(_lane(res, 1 - 1).trace, _lane(res, 1).trace)


def test_failure_is_isolated_to_its_scenario(batch64):
    good, bad = batch64
    assert bad.status[2] & sim.Status.NUMERICAL
    for i in (0, 1, 3):
        assert good.status[i] & sim.Status.NUMERICAL == 0
        np.testing.assert_array_equal(bad.trace.r[i], good.trace.r[i])
        np.testing.assert_array_equal(bad.trace.torque[i], good.trace.torque[i])
    # the broken run is frozen at its last finite state; its KPIs are NaN-marked (the NaN mass
    # is an invalid input, issue 12), the others' stay finite
    assert np.all(np.isfinite(bad.trace.vx[2]))
    assert bad.status[2] & sim.Status.INVALID_INPUT
    for k, v in bad.kpis.items():
        assert np.all(np.isfinite(v[[0, 1, 3]])), k
        assert np.isnan(v[2]), k


def test_braking_stops_and_reports_distance(batch64):
    res = _lane(batch64[0], 3)
    assert res.kpis["stopped"] == 1.0
    # distance from brake onset to < 0.5 m/s equals the integral of speed over that window
    tr = res.trace
    speed = np.hypot(tr.vx, tr.vy)
    i0 = np.searchsorted(tr.t, 0.5)
    i1 = np.argmax((speed < 0.5) & (tr.t > 0.5))
    assert res.kpis["braking_distance"] == pytest.approx(tr.distance[i1] - tr.distance[i0], abs=0.3)


def test_decimate_keeps_every_kth_step(batch64):
    tr = _lane(batch64[0], 1).trace
    dec = sim.decimate(tr, 4)
    assert dec.t.shape[0] == tr.t.shape[0] // 4
    np.testing.assert_array_equal(dec.r, tr.r[3::4])


def test_delay_and_exact_allocator_paths():
    m = man.step_steer(10.0, 30.0, t_step=0.3, duration=1.0)
    sc = sim.Scenario.default(m)
    run = lambda **kw: _np(
        jax.jit(lambda s: sim.simulate(s, sim.SimConfig(duration=1.0, **kw)))(sc)
    )
    base = run()
    late = run(delay=0.022)  # TVS_SPEC 1: PER's sensor-to-motor delay
    assert np.all(np.isfinite(late.trace.r))
    assert 0 < np.max(np.abs(late.trace.r - base.trace.r)) < 0.1
    exact = run(allocation=Allocation.EXACT)
    # both allocators solve the same problem; the regularised QP (weight 0.01) stays close
    assert np.max(np.abs(exact.trace.r - base.trace.r)) < 0.05


NAMES = [
    "controller.p_gain",
    "controller.i_gain",
    "controller.yaw_rmax[3]",
    "controller.tire.lambda_muy",
    "plant.mass",
    "plant.tire.lambda_mux",
]


def _grad_check(duration, names):
    """Gradient of yaw-rate RMS w.r.t. named parameters vs central differences (float64),
    component by component (each step scaled by the parameter's magnitude)."""
    m = man.sine_steer(10.0, steer_deg=20.0, freq=1.0, cycles=1, t_start=0.2, duration=duration)
    sc = sim.Scenario.default(m)
    cfg = sim.SimConfig(duration=duration)

    def loss(theta):
        s = sc
        for i, name in enumerate(names):
            s = params.set(s, name, theta[i])
        return sim.simulate(s, cfg).kpis["yaw_rms"]

    th = jnp.asarray([float(params.get(sc, n)) for n in names])
    g = jax.jit(jax.grad(loss))(th)
    assert np.all(np.isfinite(np.asarray(g)))
    f = jax.jit(loss)
    scale = jnp.maximum(1.0, jnp.abs(th))
    h = 1e-5
    for i in range(len(names)):
        e = jnp.zeros(len(names)).at[i].set(h * scale[i])
        fd = (f(th + e) - f(th - e)) / (2 * h)
        assert float(g[i] * scale[i]) == pytest.approx(float(fd), rel=2e-3, abs=1e-9), names[i]


def test_gradients_match_finite_differences_2000_plant_steps(x64):
    # 5 s = 334 controller periods × 6 plant substeps = 2004 plant steps
    _grad_check(5.0, NAMES)


def _scans(jaxpr, length):
    """How many `lax.scan`s of `length` iterations a jaxpr holds, nested ones included."""
    count = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            count += 1
        for sub in jaxprs_in_params(eqn.params):
            count += _scans(sub, length)
    return count


@functools.cache
def _traced_gradient(save_substeps):
    """(jaxpr, fixed-point passes) of the gradient of a batched closed-loop loss with
    `SimConfig(save_substeps=...)`, as the tuner differentiates one: the sum over two vmapped
    sine steers with the loss-aware power row (`ControllerParams.preset("tvsjax")`), with
    respect to the mass, traced only (no compile; ~8 s each, so the tests below share them).
    The passes count the calls of JAX's `batch_jaxpr` and `linearize_jaxpr` on the period
    body (`lax.scan`'s batching and linearisation fixed points)."""
    from jax._src.interpreters import ad, batching

    from tvsjax.controller import ControllerParams

    m = man.sine_steer(10.0, steer_deg=20.0, freq=1.0, cycles=1, t_start=0.2, duration=1.0)
    sc = eqx.tree_at(lambda s: s.controller, sim.Scenario.default(m),
                     ControllerParams.preset("tvsjax"))
    scs = sim.stack_scenarios([sc, sc])
    cfg = sim.SimConfig(duration=0.06, save_substeps=save_substeps)  # the trace's size is the same

    def loss(mass):
        one = jax.vmap(lambda s: sim.simulate(s, cfg).kpis["yaw_rms"])
        return jnp.sum(one(params.set(scs, "plant.mass", mass * jnp.ones(2))))

    def is_period(closed):
        eqns = closed.jaxpr.eqns
        return len(eqns) == 1 and eqns[0].params.get("policy") in (sim.SAVE_SUBSTEPS,
                                                                    sim.SAVE_ORTHANT)

    passes = {"batch": 0, "linearize": 0}

    def counting(name, fn):
        def wrapper(closed, *args, **kwargs):
            passes[name] += is_period(closed)
            return fn(closed, *args, **kwargs)
        return wrapper

    originals = batching.batch_jaxpr, ad.linearize_jaxpr
    batching.batch_jaxpr = counting("batch", originals[0])
    ad.linearize_jaxpr = counting("linearize", originals[1])
    try:
        jaxpr = jax.make_jaxpr(jax.grad(loss))(296.0).jaxpr
    finally:
        batching.batch_jaxpr, ad.linearize_jaxpr = originals
    return jaxpr, passes


def test_save_substeps_leaves_the_plant_out_of_the_recomputed_period():
    """`SimConfig.save_substeps` (simulate module docstring, Reverse-mode memory): the gradient
    runs each period's substep chain once forward and once transposed; without it the period's
    recomputation in reverse mode runs the chain a third time. Either way the loss-aware
    allocator's sign orthant is stored (`allocator.ORTHANT`; `SAVE_SUBSTEPS`, `SAVE_ORTHANT`), so
    the dual bisection that chose it (`_dual_orthant`, a loop of `_MU_ITERATIONS` steps) runs
    once, not again in each recomputed period. Counted in the traced program (no compile): a
    regression such as an unnamed output of the substep scan brings the third chain back
    without changing any value."""
    from tvsjax.allocation.solver import _MU_ITERATIONS

    n_sub = int(sim.Scenario.default(man.acceleration()).plant.n_substeps)

    def chains(save):
        jaxpr, _ = _traced_gradient(save)
        return _scans(jaxpr, n_sub), _scans(jaxpr, _MU_ITERATIONS)

    # automatic (the default): stored wherever batches run in chunks, which bound the memory
    # (`simulate.stores_substeps`): CPU devices unless the chunking is switched off. The
    # policy is chosen by `stores_substeps` alone, so where the automatic choice is "stored"
    # its trace is the explicit True's, which is then not traced a second time
    chunked = jax.local_devices()[0].platform == "cpu"
    assert sim.stores_substeps(sim.SimConfig()) is chunked
    assert sim.stores_substeps(sim.SimConfig(save_substeps=True)) is True
    assert sim.stores_substeps(sim.SimConfig(save_substeps=False)) is False
    assert chains(None) == ((2, 1) if chunked else (3, 1))
    if not chunked:
        assert chains(True) == (2, 1)
    assert chains(False) == (3, 1)
    assert sim.stores_substeps(sim.SimConfig(chunk=0)) is False
    assert sim.stores_substeps(sim.SimConfig(chunk=64)) is True
    assert sim.stores_substeps(sim.SimConfig(chunk=64, save_substeps=False)) is False


def test_the_period_is_batched_and_linearised_once():
    """`lax.scan`'s batching and linearisation rules find which carries are batched or have
    non-zero tangents by a fixed point, re-batching or re-linearising the whole period each time
    the set grows; the closed loop's initial carry is made dependent on the scenario
    (`_numerics.depends_on`), so each fixed point ends at its first pass. Counted in the
    traced gradient of a batched loss (`_traced_gradient`, either policy): with the initial
    carry as it was before (constant zeros for most states), such a trace batched the period
    twice and linearised it four times (docs/timings.md, session 25)."""
    for save in (None, False):
        assert _traced_gradient(save)[1] == {"batch": 1, "linearize": 1}, save


@pytest.mark.slow
def test_save_substeps_gives_the_same_gradient(x64):
    """The stored substeps are the values the recomputation would produce: forward values are
    identical and float64 gradients agree to rounding (the derivative itself is checked
    against finite differences above with the default, which stores them on CPU devices)."""
    m = man.sine_steer(10.0, steer_deg=20.0, freq=1.0, cycles=1, t_start=0.2, duration=1.0)
    sc = sim.Scenario.default(m)
    th = jnp.asarray([float(params.get(sc, n)) for n in NAMES])

    def both(theta):
        out = []
        for save in (True, False):
            cfg = sim.SimConfig(duration=1.0, save_substeps=save)

            def loss(theta, cfg=cfg):
                s = sc
                for i, name in enumerate(NAMES):
                    s = params.set(s, name, theta[i])
                return sim.simulate(s, cfg).kpis["yaw_rms"]

            out.append(jax.value_and_grad(loss)(theta))
        return out

    (v1, g1), (v0, g0) = jax.jit(both)(th)
    assert float(v1) == float(v0)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-9, atol=1e-12)


def test_delay_line_plan():
    # module docstring: delay = n·f + δ; PER's 22 ms at f = 15 ms is one whole period + 7 ms
    line = sim.DelayLine.plan(0.022, 0.015)
    assert (line.n_lag, line.split, line.n_hist) == (1, True, 3)
    assert line.rem == pytest.approx(0.007)
    none = sim.DelayLine.plan(0.0, 0.015)
    assert (none.n_lag, none.split, none.n_hist) == (0, False, 2)
    whole = sim.DelayLine.plan(0.030, 0.015)  # exactly two periods: one plant call per period
    assert (whole.n_lag, whole.split) == (2, False)
    assert sim.n_periods(sim.SimConfig(duration=2.5), 0.015) == 167


@pytest.mark.slow
def test_frozen_jacobian_gradient_is_a_descent_quality_approximation(x64):
    """`Ros2(frozen_jacobian=True)` (W held constant in reverse mode, dynamics.linearise): the
    derivative of the W-method with W frozen, NOT of the map that is run. Against central
    differences of the discrete map (the same setup as the 2000-plant-step test above) it was
    measured 1.1-4.2 % off per component with a gradient direction cosine of 0.9998 (it is
    cheaper to compile and run in reverse mode; docs/timings.md has the measured costs, which
    an early version of this docstring overstated). Checked: every component within 5 % and
    the direction within cos > 0.999."""
    from tvsjax import dynamics as D

    m = man.sine_steer(10.0, steer_deg=20.0, freq=1.0, cycles=1, t_start=0.2, duration=5.0)
    plant = D.PlantParams.per22(integrator=D.Ros2(frozen_jacobian=True))
    sc = eqx.tree_at(lambda s: s.plant, sim.Scenario.default(m), plant)
    cfg = sim.SimConfig(duration=5.0)

    def loss(theta):
        s = sc
        for i, name in enumerate(NAMES):
            s = params.set(s, name, theta[i])
        return sim.simulate(s, cfg).kpis["yaw_rms"]

    th = jnp.asarray([float(params.get(sc, n)) for n in NAMES])
    scale = jnp.maximum(1.0, jnp.abs(th))
    g = np.asarray(jax.jit(jax.grad(loss))(th) * scale)
    f = jax.jit(loss)
    h = 1e-5
    fd = np.asarray(
        [
            (f(th + jnp.zeros(len(NAMES)).at[i].set(h * scale[i]))
             - f(th - jnp.zeros(len(NAMES)).at[i].set(h * scale[i]))) / (2 * h)
            for i in range(len(NAMES))
        ]
    )  # fmt: skip
    for i, name in enumerate(NAMES):
        assert g[i] == pytest.approx(fd[i], rel=0.05, abs=1e-9), name
    cos = float(np.dot(g, fd) / (np.linalg.norm(g) * np.linalg.norm(fd)))
    assert cos > 0.999, cos


def test_chunk_size_cuts_a_device_slice_into_the_fewest_equal_chunks():
    # arithmetic of simulate.chunk_size (no compile): ceil(n/shards) cut into
    # k = ceil(slice/limit) chunks of ceil(slice/k) scenarios
    cfg = lambda c, **kw: sim.SimConfig(duration=1.0, chunk=c, **kw)  # noqa: E731
    assert sim.chunk_size(4096, cfg(128), 2) == 128  # 2048 per device: 16 chunks
    assert sim.chunk_size(1000, cfg(128), 2) == 125  # 500: 4 chunks of 125, no padding
    assert sim.chunk_size(300, cfg(128), 2) == 75  # 150: 2 chunks of 75 (not 128 + 22)
    assert sim.chunk_size(256, cfg(128), 2) == 0  # 128 per device: one vmap
    assert sim.chunk_size(4096, cfg(0), 2) == 0  # 0: off
    assert sim.chunk_size(4096, cfg(None), 2) == sim.CPU_CHUNK  # automatic (CPU devices here)
    exact = cfg(None, allocation=sim.Allocation.EXACT)
    assert sim.chunk_size(4096, exact, 1) == 0  # host callbacks: only when asked
    assert sim.chunk_size(10, cfg(3), 1) == 3 and sim.chunk_size(11, cfg(3), 1) == 3


def test_chunked_batch_matches_one_vmap(batch64):
    # SimConfig.chunk: a loop over chunks inside the compiled call (each device's slice of 2
    # scenarios as 2 chunks of 1 here), against the module's one-vmap float64 batch of the
    # same 4 scenarios
    a, _ = batch64
    with jax.enable_x64(True):
        scs = sim.stack_scenarios([sim.Scenario.default(m) for m in _manoeuvres()])
        assert sim.chunk_size(4, sim.SimConfig(duration=DUR, chunk=1), 2) == 1
        b = _np(sim.simulate_batch(scs, sim.SimConfig(duration=DUR, chunk=1)))
    for x, y in zip(jax.tree.leaves(a.final_plant), jax.tree.leaves(b.final_plant), strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-5)
    assert np.array_equal(a.status, b.status)
    # the same float64 arithmetic in two compiled programs: equal to round-off
    np.testing.assert_allclose(b.kpis["yaw_rms"], a.kpis["yaw_rms"], rtol=1e-9)


def test_surface_patches_off_is_chosen_only_without_patches_and_guarded():
    """`patches_off_if_unused` switches the patch coverage off only when no scenario of any
    given batch uses a patch slot; a scenario that uses one under `surface_patches=False` is
    flagged INVALID_INPUT (NaN KPIs) rather than run without its patch, and its neighbour in
    the batch is untouched."""
    from tvsjax.surface import Surface

    dry = sim.Scenario.default(man.step_steer(12.0, steer_deg=40.0, t_step=0.2, duration=1.0))
    icy = eqx.tree_at(lambda s: s.plant.surface, dry, Surface.mu_step("dry", "ice", 5.0))
    cfg = sim.SimConfig(duration=1.0, allocation=Allocation.EQUAL)
    plain = sim.stack_scenarios([dry, dry])
    assert sim.patches_off_if_unused(cfg, plain).surface_patches is False
    assert sim.patches_off_if_unused(cfg, plain, icy) is cfg
    assert sim.patches_off_if_unused(cfg, sim.stack_scenarios([dry, icy])) is cfg
    off = sim.SimConfig(duration=1.0, allocation=Allocation.EQUAL, surface_patches=False)
    res = _np(sim.simulate_batch(sim.stack_scenarios([dry, icy]), off))
    invalid = int(sim.Status.INVALID_INPUT)
    assert not res.status[0] & invalid and np.isfinite(res.kpis["ay_peak"][0])
    assert res.status[1] & invalid and np.isnan(res.kpis["ay_peak"][1])
