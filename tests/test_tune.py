"""Tuner: job validation, compile-once step, resume equivalence, gradients, verdict, CLI."""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import tomllib
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import UserError, _programs, cli, tune
from tvsjax import devices as _devices
from tvsjax.controller import Allocation
from tvsjax.tuning import step as tstep
from tvsjax.tuning import validate as tval
from tvsjax.tuning.step import programs_built

# batch_size 3 on the suite's two devices: the minibatch is padded to 4 (a copy of its last
# scenario, dropped before the loss). Chunking a device's slice (minibatches over 2 x 128 on CPU)
# is tested on its own in tests/test_devices.py; here it would cost ~17 s more compilation.
SMALL = """
[tune]
steps = 4
batch_size = 3
eval_every = 2
learning_rate = 0.05
seed = 3
[simulation]
duration = 1.0
[[train]]
kind = "constant_velocity_turn"
speed = [10.0, 14.0]
steer_deg = 60.0
t_ramp = 0.2
duration = 1.0
[[train]]
kind = "step_steer"
speed = 12.0
steer_deg = 40.0
t_step = 0.2
duration = 1.0
[[heldout]]
kind = "step_steer"
speed = 15.0
steer_deg = 30.0
t_step = 0.2
duration = 1.0
"""


def small_spec(**tune_overrides):
    doc = tomllib.loads(SMALL)
    doc["tune"].update(tune_overrides)
    return tune.parse_spec(doc, source="small job")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune_a")
    built0 = programs_built()
    res = tune.run(small_spec(), out, progress=False, validate=False)
    return res, out, programs_built() - built0


def test_default_job_is_valid():
    spec = tune.default_spec()
    assert spec.names == ["p_gain", "i_gain", "t_gain", "yaw_rmax", "ku"]
    assert len(spec.train.runs) == 6 and len(spec.heldout.runs) == 4


@pytest.mark.parametrize(
    "patch, key",
    [
        ({"tune": {"steps": 0}}, "tune.steps"),
        ({"tune": {"bogus": 1}}, "tune.bogus"),
        ({"tune": {"gradient": "approximate"}}, "tune.gradient"),
        ({"tune": {"gradient": ["exact"]}}, "tune.gradient"),
        ({"tune": {"params": {"gain": True}}}, "tune.params.gain"),
        ({"tune": {"batch_size": 9}}, "tune.batch_size"),
        ({"objective": {"yaw": -1.0}}, "objective.yaw"),
        ({"simulation": {"allocation": "exact"}}, "simulation.allocation"),
        ({"train": [{"kind": "warp_drive"}]}, "train[0]"),
    ],
)
def test_bad_jobs_name_the_key(patch, key):
    doc = tomllib.loads(SMALL)
    for section, val in patch.items():
        if isinstance(val, dict):
            doc.setdefault(section, {}).update(val)
        else:
            doc[section] = val
    with pytest.raises(UserError, match=key.replace("[", r"\[").replace("]", r"\]")):
        tune.parse_spec(doc)


def test_step_compiles_once_and_improves(uninterrupted):
    res, out, traces = uninterrupted
    # one trace of the loss (or the programs loaded from the session's program cache when an
    # earlier module of this worker built them) serves every training step and every held-out
    # evaluation: the small job's step is the two-program one (tuning.step.splits)
    assert traces == 1
    assert res.summary["nonfinite_gradients"] == 0
    # the first step's wall time (its compilation or cache load included) is part of the run's
    assert 0 < res.summary["first_step_seconds"] <= res.summary["seconds"]
    hist = res.summary["history"]
    assert len(hist) == 4 and all(np.isfinite(h["loss"]) for h in hist)
    assert (out / "checkpoint.json").exists() and (out / "result.json").exists()
    assert (out / "loss_history.png").exists() and (out / "spline.png").exists()


def test_a_warm_program_cache_skips_tracing(uninterrupted, tmp_path):
    # what the next process finds: the step's lowered program in the cache directory (the
    # in-memory programs forgotten), loaded instead of traced, with the same results
    if _programs.directory() is None:
        pytest.skip("the program cache is off (TVSJAX_COMPILATION_CACHE or TVSJAX_PROGRAM_CACHE)")
    res_a, _, _ = uninterrupted
    _programs.clear_memo()
    # the small job's step is two programs (tuning.step.splits), both loaded
    loaded = lambda: [_programs.STATS[f"loaded:tuner-{p}"] for p in ("forward", "backward")]  # noqa: E731
    traces0, loaded0 = tune.TRACES["loss"], loaded()
    res_b = tune.run(small_spec(), tmp_path, progress=False, validate=False)
    assert tune.TRACES["loss"] == traces0
    assert loaded() == [n + 1 for n in loaded0]
    for k in res_a.theta:
        np.testing.assert_array_equal(np.asarray(res_a.theta[k]), np.asarray(res_b.theta[k]))
    assert res_a.summary["history"] == res_b.summary["history"]


def test_resume_reaches_the_same_result(uninterrupted, tmp_path):
    res_a, _, _ = uninterrupted
    spec = small_spec()
    with pytest.raises(tune.Interrupted):
        tune.run(spec, tmp_path, progress=False, max_steps=2, validate=False)
    assert not (tmp_path / "result.json").exists()
    # the library names the situation (a checkpoint exists); the CLI maps it to --resume
    with pytest.raises(tune.CheckpointExists, match="holds a tuning checkpoint"):
        tune.run(spec, tmp_path, progress=False)
    traces0 = tune.TRACES["loss"]
    res_b = tune.run(spec, tmp_path, progress=False, resume=True, validate=True)
    assert tune.TRACES["loss"] == traces0  # same shapes: no recompilation
    for k in res_a.theta:
        np.testing.assert_array_equal(np.asarray(res_a.theta[k]), np.asarray(res_b.theta[k]))
    assert res_a.summary["history"] == res_b.summary["history"]
    # validation tables for {baseline, tuned} x {differentiable, exact}, and a verdict
    tables = res_b.summary["tables"]
    for lab in ("baseline", "tuned"):
        for alloc in ("differentiable", "exact"):
            assert f"{lab}/{alloc}/heldout" in tables
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["format"] == "tvsjax-tune-result" and result["finished"] is True
    assert isinstance(result["verdict"]["passed"], bool)
    assert result["controller"]["p_gain"] == pytest.approx(float(res_b.controller.p_gain))


def test_resume_refuses_another_jobs_checkpoint(uninterrupted, tmp_path):
    _, out, _ = uninterrupted
    shutil.copy(out / "checkpoint.json", tmp_path / "checkpoint.json")
    with pytest.raises(UserError, match="another job"):
        tune.run(small_spec(seed=4), tmp_path, progress=False, resume=True)


def _default_job_case(gradient):
    """(spec, loss-and-gradient function, θ, scenarios, weights) of the default job shortened to
    1.5 s, on its two binding scenarios (high steer; low grip), with `tune.gradient`; the same
    compiled program for every call with the same `gradient` (and float mode)."""
    doc = tomllib.loads(tune.DEFAULT_TOML)
    doc["tune"]["gradient"] = gradient
    doc["simulation"]["duration"] = 1.5
    for part in ("train", "heldout"):
        for t in doc[part]:
            t["duration"] = 1.5
    spec = tune.parse_spec(doc)
    job = tune._config.build_job(spec.train)
    f = tune.make_loss(spec, job.sim_config, sharpness=spec.tune["sharpness_start"])
    cp0 = jax.tree.map(lambda a: a[0], job.scenarios.controller)
    theta = tune.init_theta(spec.names, cp0)
    names = job.names
    pick = [names.index(n) for n in names if "16" in n or "lowgrip" in n][:2]
    assert len(pick) == 2, names
    return spec, f, theta, tune._take(job.scenarios, pick), jnp.ones(len(pick))


def test_default_job_gradient_matches_finite_differences_and_reaches_every_group(x64):
    """The tuning loss's reverse-mode gradient on the default job's own binding scenarios (high
    steer; low grip) with the smooth yaw saturation it trains with (`tune.sharpness_start`),
    shortened to 1.5 s, with the exact derivative (`tune.gradient = "exact"`; the default,
    W frozen, is checked against it in the next test): (1) every default group gets a non-zero
    gradient; (2) it matches a float64 central difference of the loss along a random direction
    (relative 1e-4; measured 8e-9 at h = 1e-5). One program for both checks (they were two
    float32/float64 tests on different jobs, ~70 s of compilation each)."""
    spec, f, theta, sc, w = _default_job_case("exact")
    (loss, _), g = f(theta, sc, w)
    assert np.isfinite(float(loss))
    for group, on in spec.groups.items():
        if on:
            norm = sum(float(jnp.sum(jnp.abs(g[n]))) for n in tune.GROUPS[group])
            assert np.isfinite(norm) and norm > 1e-6, group
    rng = np.random.default_rng(0)
    direction = {k: jnp.asarray(rng.normal(size=np.shape(v))) for k, v in theta.items()}
    h = 1e-5
    plus = {k: theta[k] + h * direction[k] for k in theta}
    minus = {k: theta[k] - h * direction[k] for k in theta}
    fd = (f(plus, sc, w)[0][0] - f(minus, sc, w)[0][0]) / (2 * h)
    ad = sum(float(jnp.sum(g[k] * direction[k])) for k in theta)
    assert ad == pytest.approx(float(fd), rel=1e-4, abs=1e-8)


def test_default_gradient_is_the_frozen_jacobian_one_close_to_the_exact_one(x64):
    """`tune.gradient` defaults to "frozen_jacobian" (W held constant in reverse mode,
    `tvsjax.tuning.spec.GRADIENTS`): the loss is the same number as with "exact", bit for bit
    (the forward program only gains stop_gradients), and the gradient is that of the W-method
    with W frozen, close to the exact one, which the test above checks against finite
    differences. Bounds from the measurements of this approximation (tests/test_simulate.py's
    plant-level check: 1.1-4.2 % per component, direction cosine 0.9998): each tuned leaf's
    gradient within 5 % of its exact one (2-norm), the whole within cosine 0.999."""
    spec, f_exact, theta, sc, w = _default_job_case("exact")
    _, f_frozen, _, _, _ = _default_job_case("frozen_jacobian")
    assert tune.parse_spec(tomllib.loads(tune.DEFAULT_TOML)).tune["gradient"] == "frozen_jacobian"
    (loss_e, _), g_e = f_exact(theta, sc, w)
    (loss_f, _), g_f = f_frozen(theta, sc, w)
    assert float(loss_f) == float(loss_e)
    for name in spec.names:
        a, b = np.ravel(g_f[name]), np.ravel(g_e[name])
        assert np.all(np.isfinite(a)), name
        assert np.linalg.norm(a - b) <= 0.05 * np.linalg.norm(b) + 1e-9, name
    va = np.concatenate([np.ravel(g_f[n]) for n in spec.names])
    vb = np.concatenate([np.ravel(g_e[n]) for n in spec.names])
    assert float(va @ vb / (np.linalg.norm(va) * np.linalg.norm(vb))) > 0.999


def _gradient_case(cvar_weight, duration=None):
    """(spec, args) for `_loss`/`_loss_and_grad`: the small job with unequal weights, the
    smoothness penalty and CVaR at `cvar_weight` in the loss, a minibatch of 3 (padded to 4 on
    the suite's two devices) in chunks of 1, θ off zero."""
    doc = tomllib.loads(SMALL)
    doc["tune"].update(cvar_weight=cvar_weight, cvar_level=0.4)
    doc.setdefault("objective", {})["smoothness"] = 0.5
    if duration is not None:
        doc["simulation"]["duration"] = duration
        for t in doc["train"] + doc["heldout"]:
            t["duration"] = duration
    spec = tune.parse_spec(doc)
    assert "yaw_rmax" in spec.names  # the smoothness penalty has something to act on
    job = tune._config.build_job(spec.train)
    sc = tune._take(job.scenarios, [0, 1, 2])
    cfg = dataclasses.replace(job.sim_config, chunk=1)
    theta = tune.init_theta(spec.names, jax.tree.map(lambda a: a[0], sc.controller))
    rng = np.random.default_rng(1)
    theta = {k: v + 0.05 * rng.normal(size=np.shape(v)) for k, v in theta.items()}
    objective, robust = tstep._static(spec)
    return spec, (theta, sc, jnp.array([1.0, 2.0, 0.5]), jnp.asarray(2.0), cfg, objective, robust)


def _both_gradients(args):
    """The tuner's gradient and JAX's reverse mode through the whole loss, each through a jit
    of a fresh closure (so neither shares a trace with another test's program)."""
    theta, rest = args[0], args[1:]
    per = jax.jit(lambda th: tstep._loss_and_grad(th, *rest))
    whole = jax.jit(lambda th: jax.value_and_grad(lambda t: tstep._loss(t, *rest),
                                                  has_aux=True)(th))
    return per(theta), whole(theta)


def _assert_same_gradient(spec, got, ref, rtol):
    (loss, aux), g = got
    (loss_ref, aux_ref), g_ref = ref
    assert float(loss) == pytest.approx(float(loss_ref), rel=1e-12)
    np.testing.assert_allclose(aux["objective"], aux_ref["objective"], rtol=1e-12)
    for name in spec.names:
        a, b = np.ravel(g[name]), np.ravel(g_ref[name])
        assert np.all(np.isfinite(a)) and np.linalg.norm(b) > 0, name
        assert np.linalg.norm(a - b) <= rtol * np.linalg.norm(b), name


def _use_surrogate(monkeypatch, spec):
    """Replace the closed loop by a cheap smooth function of each scenario's tuned controller
    values (different per scenario), and the objective by its square, so a test's programs
    compile in seconds."""

    def surrogate(scenario, config):
        cp = scenario.controller
        c = 1.0 + jnp.tanh(scenario.manoeuvre.v0 / 10.0 - 1.0)  # differs per scenario
        x = sum(jnp.sum(jnp.sin(c * jnp.asarray(tstep._params.get(cp, n)))) for n in spec.names)
        return types.SimpleNamespace(kpis={"x": x}, status=jnp.int32(0))

    monkeypatch.setattr(tstep._sim, "simulate", surrogate)
    monkeypatch.setattr(tstep._obj, "scenario_objective",
                        lambda res, s, w: (res.kpis["x"] ** 2, {"x": res.kpis["x"]}))


@pytest.mark.parametrize("cvar_weight", [0.0, 1.0])
def test_gradient_by_chunk_composes_like_reverse_mode(cvar_weight, x64, monkeypatch):
    """The tuner's gradient (`_loss_and_grad`: each chunk's part of the chain rule through the
    aggregate computed inside the chunk, by chunk for the mean loss and by scenario with CVaR)
    against JAX's reverse mode through the whole loss (`jax.value_and_grad` of `_loss`, the
    tuner's method before session 16), with the closed loop replaced by a cheap smooth
    function of each scenario's tuned controller values (so it compiles in seconds): the same
    derivative computed in another order, so equal to float64 rounding (bound 1e-10), with
    unequal weights, CVaR (at `cvar_weight`), the smoothness penalty, padding and chunks. The
    closed loop itself: the slow test below and the finite-difference test above."""
    spec, args = _gradient_case(cvar_weight)
    _use_surrogate(monkeypatch, spec)
    got, ref = _both_gradients(args)
    assert len(set(np.round(np.asarray(got[0][1]["objective"]), 9))) == 3
    _assert_same_gradient(spec, got, ref, rtol=1e-10)


def _surrogate_steps(monkeypatch, cvar_weight, chunk):
    """The small job of `_gradient_case(cvar_weight)` with `SimConfig.chunk` = `chunk`, the
    surrogate closed loop (`_use_surrogate`): (spec, (θ, scenarios, weights, config, objective,
    robust), `make_step`'s step, the one-program step `_step_impl` jitted on its own at
    sharpness 2 as `one(θ, state, update)`, the initial optimiser state)."""
    spec, args = _gradient_case(cvar_weight)
    theta, sc, w, _, cfg, objective, robust = args
    cfg = dataclasses.replace(cfg, chunk=chunk)
    _use_surrogate(monkeypatch, spec)
    opt, step = tstep.make_step(spec, cfg)
    items = tuple(sorted(spec.tune.items()))
    one = jax.jit(lambda th, st, update: tstep._step_impl(th, st, sc, w, 2.0, update, cfg,
                                                          objective, robust, items))
    return spec, (theta, sc, w, cfg, objective, robust), step, one, opt.init(theta)


def test_the_two_program_step_is_the_one_program_step(x64, monkeypatch):
    """`make_step`'s step where `splits` holds (the mean loss, one chunk per device: the default
    job) runs a forward program (the loss and the residuals of its reverse pass, `jax.vjp`) and
    a backward program (the gradient and the optax update), prepared together at the first call
    (`_compile_split`). Against the one-program step (`_step_impl`, reverse mode through the
    whole loss) on the small job with unequal weights, the smoothness penalty and padding, the
    closed loop replaced by the cheap surrogate above: the same loss, objectives, θ, optimiser
    state and gradient (against `_loss_and_grad`) to float64 rounding (bound 1e-10); an
    evaluation (`update` False) runs the forward program only and leaves θ as it is; and the
    later calls compile nothing. The objective's spec (smoothness 0.5, CVaR level 0.4)
    is this test's alone, so no other test's call shares these traced programs."""
    # chunk None: one chunk per device, the split step (chunks of 1 would not split)
    spec, (theta, sc, w, cfg, objective, robust), step, one, state = _surrogate_steps(
        monkeypatch, 0.0, None)
    assert tstep.splits(sc, cfg, robust)
    assert not tstep.splits(sc, dataclasses.replace(cfg, chunk=1), robust)
    items = tuple(sorted(spec.tune.items()))
    got, ref = step(theta, state, sc, w, 2.0, True), one(theta, state, True)
    assert float(got[2]) == pytest.approx(float(ref[2]), rel=1e-12)
    np.testing.assert_allclose(got[3]["objective"], ref[3]["objective"], rtol=1e-12)
    assert bool(got[4]) and bool(ref[4])
    for a, b in zip(jax.tree.leaves(got[:2]), jax.tree.leaves(ref[:2]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)
    # the gradient itself (the update clips it to `clip_norm`, which hides its scale)
    sharp = jnp.asarray(2.0, float)
    fargs = (theta, sc, w, sharp, cfg, objective, robust)
    key = _programs.signature(fargs)
    _, _, residuals = tstep._forward(key, *fargs)
    if jax.local_device_count() > 1:  # split where they were computed, nothing gathered
        placed = [r.sharding == tstep._residual_placement(r.shape, 2) for r in residuals]
        assert all(placed) and any(r.sharding == _devices.along_batch(2) for r in residuals)
    grad = tstep._backward(key, residuals, theta, state, sc, w, sharp, cfg, objective, robust,
                           items)[3]
    (_, _), grad_ref = jax.jit(lambda th: tstep._loss_and_grad(th, *fargs[1:]))(theta)
    for name in spec.names:
        a, b = np.ravel(grad[name]), np.ravel(grad_ref[name])
        assert np.linalg.norm(b) > 0 and np.linalg.norm(a - b) <= 1e-10 * np.linalg.norm(b)

    compiled = []

    def count(event, duration, **kw):
        compiled.append(event) if event.endswith("backend_compile_duration") else None

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        again = step(theta, state, sc, w, 2.0, True)
        held = step(theta, state, sc, w, 2.0, False)
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert compiled == []
    assert float(again[2]) == float(got[2]) and float(held[2]) == float(got[2])
    for a, b in zip(jax.tree.leaves(held[:2]), jax.tree.leaves((theta, state)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("stacked", [True, False])
def test_exact_validation_is_one_program_for_both_sets_and_controllers(stacked, x64,
                                                                       monkeypatch):
    """`validate_exact` runs both sets under both controllers as one batch (one compiled
    exact-allocator program, whose host callbacks keep it out of JAX's persistent cache), or
    set by set where the sets do not stack: either way every table holds what
    `_objective_set` gives for that set and θ alone (surrogate closed loop, `_use_surrogate`;
    float64, so equal to rounding)."""
    spec = small_spec()
    _use_surrogate(monkeypatch, spec)
    sets = {"train": tune._config.build_job(spec.train),
            "heldout": tune._config.build_job(spec.heldout)}
    cp0 = jax.tree.map(lambda a: a[0], sets["train"].scenarios.controller)
    rng = np.random.default_rng(5)
    theta = {k: np.asarray(v) + 0.1 * rng.normal(size=np.shape(v))
             for k, v in tune.init_theta(spec.names, cp0).items()}
    if not stacked:
        monkeypatch.setattr(tval, "_stack", lambda trees: None)
    calls = []
    inner = tval._objective_set
    monkeypatch.setattr(tval, "_objective_set", lambda *a: calls.append(1) or inner(*a))
    cfg = sets["train"].sim_config
    tables = tval.validate_exact(spec, sets, theta, cfg)
    assert len(calls) == (1 if stacked else 4)
    exact = dataclasses.replace(cfg, allocation=Allocation.EXACT)
    objective = tuple(sorted(spec.objective.items()))
    for label, th in (("baseline", {k: 0.0 * v for k, v in theta.items()}), ("tuned", theta)):
        for part, job in sets.items():
            n = len(job.names)
            rows = {k: np.broadcast_to(v, (n,) + np.shape(v)) for k, v in th.items()}
            obj = np.asarray(inner(job.scenarios, rows, exact, objective)[0])
            got = tables[f"{label}/exact/{part}"]
            assert got["names"] == list(job.names)
            np.testing.assert_allclose(got["objective"], obj, rtol=1e-12)
    assert tables["tuned/exact/train"]["objective"] != tables["baseline/exact/train"]["objective"]


def test_sets_stack_only_with_equal_leaves():
    a = {"x": np.ones((2, 3)), "y": np.zeros(2, np.int32)}
    b = {"x": np.full((1, 3), 2.0), "y": np.ones(1, np.int32)}
    out = tval._stack([a, b])
    np.testing.assert_array_equal(out["x"], [[1, 1, 1], [1, 1, 1], [2, 2, 2]])
    np.testing.assert_array_equal(out["y"], [0, 0, 1])
    assert tval._stack([a, {"x": np.ones((1, 4)), "y": b["y"]}]) is None  # trailing shape
    assert tval._stack([a, {"x": b["x"], "y": np.ones(1)}]) is None  # dtype
    assert tval._stack([a, {"x": b["x"]}]) is None  # structure


@pytest.mark.parametrize("cvar_weight, chunk", [(1.0, None), (0.0, 1)])
def test_cvar_and_chunked_minibatches_keep_the_one_program_step(cvar_weight, chunk, x64,
                                                                 monkeypatch):
    """With CVaR, or with several chunks per device (chunks of 1 here), `make_step`'s step is
    the one-program step (`_step`, per-chunk reverse passes): it returns what `_step_impl`
    returns when jitted on its own (the same program; surrogate closed loop as above), and an
    evaluation leaves θ and the optimiser state as they are."""
    _, (theta, sc, w, cfg, _, robust), step, one, state = _surrogate_steps(
        monkeypatch, cvar_weight, chunk)
    assert not tstep.splits(sc, cfg, robust)
    for update in (True, False):
        got, ref = step(theta, state, sc, w, 2.0, update), one(theta, state, update)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    for a, b in zip(jax.tree.leaves(got[:2]), jax.tree.leaves((theta, state)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_backward_program_is_traced_after_a_loaded_forward_program(x64, monkeypatch,
                                                                       tmp_path):
    """A program cache that holds the two-program step's forward program but not its backward
    one (a pruned or unwritable entry): the next process loads the forward program, traces the
    backward one from an abstract trace of the forward pass (`_backward_impl`) and gets the
    same step as the process that traced both (surrogate closed loop as above; bit for bit)."""
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(_programs, "_MEMO", {})
    cache = _programs.enable(tmp_path / "programs")
    monkeypatch.setattr(tstep, "_RESIDUALS", {})
    _, (theta, sc, w, _, _, _), step, _, state = _surrogate_steps(monkeypatch, 0.0, None)
    first = step(theta, state, sc, w, 1.5, True)
    (backward,) = cache.glob("tuner-backward-*")
    backward.unlink()
    _programs.clear_memo()
    tstep._RESIDUALS.clear()  # as a new process: nothing traced yet
    loaded = _programs.STATS["loaded:tuner-forward"]
    again = step(theta, state, sc, w, 1.5, True)
    assert _programs.STATS["loaded:tuner-forward"] == loaded + 1
    assert list(cache.glob("tuner-backward-*"))  # traced and stored again
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
@pytest.mark.parametrize("cvar_weight", [0.0, 1.0])
def test_gradient_by_chunk_is_reverse_mode_through_the_closed_loop(cvar_weight, x64):
    """As above, through the closed loop (the small job at 0.4 s; ~70 s of compilation each):
    equal to float64 rounding (measured 1e-12 relative on the default job; bound 1e-9)."""
    spec, args = _gradient_case(cvar_weight, duration=0.4)
    got, ref = _both_gradients(args)
    _assert_same_gradient(spec, got, ref, rtol=1e-9)


def test_cli_show_config_and_errors(tmp_path, capsys):
    assert cli.main(["tune", "--show-config"]) == 0
    assert "[tune]" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[tune]\nsteps = -1\n")
    assert cli.main(["tune", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "tune.steps" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert cli.main(["tune", "--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


@functools.cache
def _sine_steer_and_braking():
    """(scenarios, result) of two 1.5 s runs of PER's car, a 60° sine steer at 12 m/s and a
    braking from 18 m/s, simulated once for the tests that read recorded plant signals."""
    from tvsjax import manoeuvres as man
    from tvsjax import simulate as sim

    ms = [
        man.sine_steer(12.0, 60.0, freq=0.5, t_start=0.2, duration=1.5),
        man.braking(18.0, t_brake=0.3, duration=1.5),
    ]
    scenarios = sim.stack_scenarios([sim.Scenario.default(m) for m in ms])
    return scenarios, sim.simulate_batch(scenarios, sim.SimConfig(duration=1.5))


def test_controller_tire_alone_fits_vehicle_data():
    # The plant's tire is PER's fit on a road with mu_road = 2/3 (TVS_SPEC 4 decision), so the
    # vehicle's own force samples are reproduced by that model to round-off of the integrator
    # (~2 N); PER's Calspan fit (the start) misses them by hundreds of N.
    from tvsjax import tire

    _, res = _sine_steer_and_braking()
    data = tune.vehicle_tire_data(res)
    assert len(data) > 500

    def rms(p, **kw):
        fx, fy = tire.tire_forces(p, data.fz, data.alpha, data.slip, **kw)
        return float(
            np.sqrt(np.mean((np.asarray(fx) - data.fx) ** 2 + (np.asarray(fy) - data.fy) ** 2))
        )

    assert rms(tire.TireParams.per22(), mu_road=2 / 3) < 5.0  # the truth reproduces the data
    start = rms(tire.TireParams.per22())
    fit = tune.fit_controller_tire(data, steps=300)
    assert rms(fit.params) < min(0.1 * start, 20.0)


# --- issue 10: fixed targets, a yaw limit that learns, the package split -----------------------


def test_targets_do_not_move_with_the_tuned_parameters():
    # the yaw target is the job's reference vehicle: the same for PER's controller and a
    # controller with another K_u and r_max, on the same recorded plant signals (the sine
    # steer of the runs above)
    scenarios, res = _sine_steer_and_braking()
    sc = jax.tree.map(lambda a: a[0], scenarios)
    one = jax.tree.map(lambda a: a[0], res)
    w = tune.default_spec().objective
    other = tune.apply_theta(sc.controller, {"ku": jnp.asarray(-1.0),
                                             "yaw_rmax": -0.5 * jnp.ones(10)})
    a = tune.yaw_target(one, sc, w)
    b = tune.yaw_target(one, eqx.tree_at(lambda s: s.controller, sc, other), w)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # closed form (module docstring of tvsjax.tuning.objective) at every sample, where the
    # linear target is below the friction cap and where it is capped
    tr = one.trace
    v = np.hypot(np.asarray(tr.vx), np.asarray(tr.vy))
    lin = np.asarray(tr.delta) * v / (1.575 + w["target_understeer"] * v * v)
    cap = w["target_ay"] * float(jnp.mean(sc.plant.mu_road)) / v
    assert 0 < np.sum(np.abs(lin) > cap) < len(lin)
    np.testing.assert_allclose(np.asarray(a), np.clip(lin, -cap, cap), rtol=1e-3, atol=1e-5)


def test_library_messages_speak_run_directories_not_flags(tmp_path):
    with pytest.raises(tune.NothingToResume) as exc:
        tune.run(small_spec(), tmp_path / "none", progress=False, resume=True)
    assert "--" not in str(exc.value)
    assert cli.main(["tune", "--out", str(tmp_path / "none2"), "--resume"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tune_ablation", "tune_robust"])
def test_tuning_experiments_smoke(tmp_path, name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--smoke", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["smoke"] is True and s["rows"]
