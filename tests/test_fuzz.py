"""Property-based fuzzing of the documented envelope (`tvsjax.envelope`), with hypothesis.

Every example is a whole BATCH of cases (a fixed number), built as data and run through one
jitted batched call, so all examples share one compiled program. Derandomised (fixed seed),
small budgets; the large campaign is `experiments/fuzz_envelope.py` (1e5 cases).

- closed loop, forward (default): finite states, finite KPIs, consistent status flags
  (`envelope.audit`); the batch shape and `SimConfig` are those of `tests/test_standstill.py`,
  so in one pytest run the compiled program is shared.
- plant derivatives: 20 plant steps from random states inside the envelope (incl. rest and
  walking-to-zero speeds) with random held inputs (steer ±120°, torque ±25 N·m, brake 0–8 MPa,
  μ 0.2–1.5, split μ, mass ±20 %): finite states and finite derivatives of the end state
  w.r.t. mass, μ, the tire's λ_μx and the torque command; forward mode by default (cheap to
  compile), reverse mode (per-leaf gradients) under slow.
- closed loop, reverse-mode gradients (slow: compiling the closed loop's gradient costs
  ~100 s of CPU): `envelope.evaluate` over the same kind of batches.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tvsjax import dynamics as dyn
from tvsjax import envelope as env
from tvsjax import simulate as sim
from tvsjax.controller import ControllerParams

N_CASES = 8  # = the standstill test's batch
DURATION = 3.0  # = the standstill test's SimConfig
FUZZ = settings(
    derandomize=True,
    max_examples=4,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _rng(key):
    lo, hi = env.ENVELOPE[key]
    return st.floats(lo, hi, allow_nan=False)


case = st.fixed_dictionaries(
    {
        "kind": st.integers(0, len(env.KINDS) - 1),
        "v0": st.one_of(st.just(0.0), _rng("v0")),
        "steer_deg": st.one_of(st.sampled_from([-120.0, 0.0, 120.0]), _rng("steer_deg")),
        "mu": _rng("mu"),
        "mass_scale": _rng("mass_scale"),
        "pedal": st.one_of(st.sampled_from([-1.0, 1.0]), _rng("pedal")),
        "mu_left": st.one_of(st.just(1.0), _rng("mu_left")),
        "t_event": _rng("t_event"),
        "seed": st.integers(0, 2**31 - 1),
    }
)
batches = st.lists(case, min_size=N_CASES, max_size=N_CASES)


def _report(cases, flags):
    bad = [i for i in range(len(cases)) if not all(v[i] for v in flags.values())]
    return [(cases[i], {k: bool(v[i]) for k, v in flags.items()}) for i in bad]


@FUZZ
@given(batches)
def test_closed_loop_envelope_forward(cases):
    res = sim.simulate_batch(env.build(cases, DURATION), sim.SimConfig(duration=DURATION))
    res = jax.tree.map(np.asarray, res)
    flags = env.audit(res, {})
    flags.pop("finite_grads")  # no gradients in this test
    assert not _report(cases, flags), _report(cases, flags)


# --- plant gradients ------------------------------------------------------------------------

plant_case = st.fixed_dictionaries(
    {
        "v0": st.one_of(st.sampled_from([0.0, 1e-6, 1e-3, 0.3]), _rng("v0")),
        "vy0": st.floats(-1.0, 1.0),
        "r0": st.floats(-1.0, 1.0),
        "steer_deg": st.one_of(st.sampled_from([-120.0, 120.0]), _rng("steer_deg")),
        "torque": st.one_of(st.sampled_from([-25.0, 0.0, 25.0]), st.floats(-25.0, 25.0)),
        "brake": st.one_of(st.just(0.0), st.floats(0.0, 8.0)),
        "mu": _rng("mu"),
        "mu_left": st.one_of(st.just(1.0), _rng("mu_left")),
        "mass_scale": _rng("mass_scale"),
    }
)
plant_batches = st.lists(plant_case, min_size=16, max_size=16)
PLANT_KEYS = ("v0", "vy0", "r0", "steer_deg", "torque", "brake", "mu", "mu_left", "mass_scale")


def _end_state(theta, x):
    """Plant state after 20 steps (15 ms) from a case's start state with held inputs, and a
    scalar of it; `theta` holds the differentiated leaves."""
    v0, vy0, r0, steer_deg, brake, mu_left = x
    scale = jnp.minimum(v0, 1.0)  # near rest the sideways motion shrinks with the speed
    mu4 = theta["mu"] * jnp.stack([mu_left, 1.0, mu_left, 1.0])
    p = eqx.tree_at(
        lambda q: (q.mass, q.mu_road, q.tire.lambda_mux),
        dyn.PlantParams.per22(),
        (theta["mass"], mu4, theta["lambda_mux"]),
    )
    s0 = dyn.PlantState.initial(v0, params=p, vy0=vy0 * scale, r0=r0 * scale)
    inp = dyn.PlantInput(steer=jnp.deg2rad(steer_deg), torque=theta["torque"], brake=brake)

    def body(s, _):
        return dyn.step(p, s, inp, 0.015)[0], None

    s1, _ = jax.lax.scan(body, s0, None, length=20)
    loss = s1.vx + s1.vy + s1.r + 0.01 * jnp.sum(s1.omega) + 1e-3 * s1.e_batt
    return loss, s1


@functools.cache
def _plant_fn(mode):
    """Batched derivatives of `_end_state`: "reverse" gives the gradient per leaf; "forward"
    one directional derivative along all leaves at once (all-ones tangent: finite iff every
    partial is finite, barring exact inf − inf cancellation), far cheaper to compile (the
    reverse pass of the plant step takes XLA ~1–2 min on CPU, tests/test_dynamics.py)."""
    if mode == "reverse":
        g = jax.grad(_end_state, has_aux=True)
        return jax.jit(jax.vmap(lambda th, x: g(th, x)))

    def fwd(th, x):
        tang = jax.tree.map(jnp.ones_like, th)
        (loss, s1), (dloss, ds1) = jax.jvp(lambda t: _end_state(t, x), (th,), (tang,))
        return {"directional": dloss, "state_tangent": ds1}, s1

    return jax.jit(jax.vmap(fwd))


def _plant_check(cases, mode):
    col = {k: np.asarray([c[k] for c in cases], dtype=np.float32) for k in PLANT_KEYS}
    theta = {
        "mass": jnp.asarray(col["mass_scale"] * env.MASS_PER22),
        "mu": jnp.asarray(col["mu"]),
        "lambda_mux": jnp.ones(len(cases)),
        "torque": jnp.asarray(np.repeat(col["torque"][:, None], 4, axis=1)),
    }
    x = tuple(jnp.asarray(col[k]) for k in ("v0", "vy0", "r0", "steer_deg", "brake", "mu_left"))
    derivs, s1 = _plant_fn(mode)(theta, x)
    named = {"state": s1, "derivatives": derivs}
    for name, tree in named.items():
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            a = np.asarray(leaf).reshape(len(cases), -1)
            bad = ~np.isfinite(a).all(axis=1)
            assert not bad.any(), (name, jax.tree_util.keystr(path),
                                   [cases[i] for i in np.nonzero(bad)[0]])


@FUZZ
@given(plant_batches)
def test_plant_derivatives_finite_in_envelope(cases):
    _plant_check(cases, "forward")


@pytest.mark.slow
@FUZZ
@given(plant_batches)
def test_plant_gradients_finite_in_envelope(cases):
    _plant_check(cases, "reverse")


# --- closed-loop gradients (slow) -----------------------------------------------------------


@functools.cache
def _evaluator():
    return env.make_evaluator(sim.SimConfig(duration=1.5))


@pytest.mark.slow
@settings(FUZZ, max_examples=3)
@given(batches)
def test_closed_loop_envelope_gradients(cases):
    res, grads = _evaluator()(env.build(cases, 1.5))
    flags = env.audit(jax.tree.map(np.asarray, res), grads)
    assert not _report(cases, flags), _report(cases, flags)


def test_walking_speed_hold_settles_instead_of_limit_cycling():
    """Issue 12's fuzz case 72136 (seed 0 of 1e5): a step steer holding 0.22 m/s. PER's pedal
    is a power demand, so an unscheduled speed PI has a loop gain dt·kp·P_batt/(m·v) ≈ 5.5 per
    period there (> 2: a period-2 limit cycle whose derivative overflowed float32); the
    driver's low-speed gain schedule (`tvsjax.driver` docstring) brings it to ≈ 0.4. Scenarios
    4–7 switch the schedule off (`gain_floor` = 1) as the control: their pedal must still flip
    sign in most periods, else this test no longer exercises the cause."""
    row = {"kind": 0, "v0": 0.2199748041726013, "steer_deg": 1.9245708492584725,  # step_steer
           "mu": 0.49729479655452946, "mass_scale": 0.8725617805657219,
           "pedal": 0.3913980645841577, "mu_left": 1.0, "t_event": 0.2896213037084928,
           "seed": 289370858}  # fmt: skip
    sc = env.build([row] * N_CASES, DURATION)
    off = jnp.arange(N_CASES) >= N_CASES // 2
    sc = eqx.tree_at(lambda s: s.driver.gain_floor, sc, jnp.where(off, 1.0, sc.driver.gain_floor))
    res = sim.simulate_batch(sc, sim.SimConfig(duration=DURATION))
    pedal = np.asarray(res.trace.pedal)
    assert np.all(np.isfinite(pedal))
    flips = np.sum(np.sign(pedal[:, 1:]) * np.sign(pedal[:, :-1]) < 0, axis=1)
    n = pedal.shape[1]
    assert np.all(flips[~np.asarray(off)] <= 2), flips
    assert np.all(flips[np.asarray(off)] > n // 4), flips  # the control still limit-cycles


def test_envelope_cases_reproduce_from_their_row():
    """A case row alone rebuilds its scenario (what the fuzz reports print)."""
    rows = env.sample(np.random.default_rng(5), 3)
    a = env.build(rows, 2.0)
    b = env.build([rows[1]], 2.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x)[1], np.asarray(y)[0])
    assert math.isclose(float(a.plant.mass[1]), rows[1]["mass_scale"] * 296.0, rel_tol=1e-6)


def test_envelope_cases_run_a_named_controller_preset():
    """`envelope.build(..., controller=NAME)` puts `ControllerParams.preset(NAME)` in every case
    (the campaign's `--controller`); the default stays PER22's; an unknown name is refused."""
    rows = env.sample(np.random.default_rng(5), 2)
    per22, tv = env.build(rows, 2.0), env.build(rows, 2.0, "tvsjax")
    ref = ControllerParams.preset("tvsjax")
    assert (tv.controller.power_row, tv.controller.power_speed) == (ref.power_row,
                                                                     ref.power_speed)
    assert per22.controller.power_speed == ControllerParams.per22().power_speed == "measured"
    assert tv.controller.power_speed == "free_rolling"
    np.testing.assert_array_equal(np.asarray(tv.controller.p_gain), [ref.p_gain] * 2)
    with pytest.raises(ValueError, match="unknown controller preset 'warp'"):
        env.build(rows, 2.0, "warp")
