"""The tuning loop (`run`): minibatch steps, held-out evaluation, early stopping, checkpoint,
then validation with the exact allocator and the result files (issue 5, 9, 10).

Each step draws a minibatch of training scenarios with a NumPy generator seeded by
(seed, step), so a resumed job draws the same minibatches; every `eval_every` steps the held-out
objective (hard yaw clip) is evaluated; the best θ is kept; training stops early after
`patience` evaluations without improvement. After every step the checkpoint is committed
(`tvsjax.tuning.checkpoint`). The baseline (θ = 0) competes as a candidate: if the best held-out
value is not below the baseline's, the baseline is returned.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import config as _config
from tvsjax import devices as _devices
from tvsjax import simulate as _sim
from tvsjax._errors import UserError
from tvsjax._io import write_json, write_text
from tvsjax._version import __version__
from tvsjax.controller import ControllerParams
from tvsjax.rundir import NotARunDir, RunDirNotWritable
from tvsjax.tuning import checkpoint as _ckpt
from tvsjax.tuning import report as _report
from tvsjax.tuning import validate as _val
from tvsjax.tuning.errors import CheckpointExists, Interrupted, NothingToResume
from tvsjax.tuning.spec import TuneSpec, dump_spec
from tvsjax.tuning.step import TRACES, apply_theta, init_theta, make_step, sharpness_at


@dataclasses.dataclass
class TuneResult:
    """What `run` returns (also written to the run directory)."""

    theta: dict
    controller: ControllerParams
    baseline: ControllerParams
    summary: dict
    result: dict


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, cwd=os.path.dirname(os.path.abspath(__file__)))
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _finite(x: float):
    return float(x) if math.isfinite(float(x)) else None


def run(spec: TuneSpec, out_dir, *, resume: bool = False, progress: bool = True,
        max_steps: int | None = None, validate: bool = True) -> TuneResult:
    """Run (or resume) a tuning job into `out_dir`.

    `CheckpointExists` if `out_dir` holds a checkpoint and `resume` is False; `NothingToResume`
    if `resume` and there is none; `Interrupted` after `max_steps` steps in this call (tests of
    interruption); `validate` runs the exact-allocator check.
    """
    from tqdm.auto import tqdm

    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise NotARunDir(Path(out_dir), f"{out_dir}: exists and is not a directory")

    if (spec.train.simulation.x64 or spec.heldout.simulation.x64) and not jax.config.jax_enable_x64:
        raise UserError(
            "simulation.x64 = true asks for float64, but JAX runs in float32 and the tuner runs "
            "in the precision JAX was started with: enable float64 where the program starts "
            "(the tvsjax command's global x64 option, or jax.config.update('jax_enable_x64', "
            "True) in Python), or remove simulation.x64"
        )
    if _ckpt.exists(out_dir) and not resume:
        raise CheckpointExists(out_dir)
    if resume and not _ckpt.exists(out_dir):
        raise NothingToResume(out_dir)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise RunDirNotWritable(Path(out_dir), f"{out_dir}: cannot create it ({exc})") from None

    t_start = time.perf_counter()
    train = _config.build_job(spec.train)
    held = _config.build_job(spec.heldout)
    # one program for both sets: the road patches' coverage is skipped when neither uses
    # one (SimConfig.surface_patches; the same values, a cheaper gradient)
    sim_config = _sim.patches_off_if_unused(train.sim_config, train.scenarios, held.scenarios)
    tune = spec.tune
    batch = tune["batch_size"]
    n_train, n_held = len(train.names), len(held.names)
    cp0 = jax.tree.map(lambda a: a[0], train.scenarios.controller)
    theta = init_theta(spec.names, cp0)
    opt, step_fn = make_step(spec, sim_config)
    opt_state = opt.init(theta)
    traces0 = TRACES["loss"]

    history: list[dict] = []
    best = {"heldout": None, "step": 0, "bad_evals": 0}
    best_theta = theta
    step, done, nonfinite = 0, False, 0
    if resume:
        like = {"theta": theta, "opt_state": opt_state, "best_theta": theta}
        state, trees, history = _ckpt.load(out_dir, spec.hash, like)
        theta, opt_state, best_theta = trees["theta"], trees["opt_state"], trees["best_theta"]
        step, best, done = state["step"], state["best"], state["done"]
        nonfinite = state["nonfinite_gradients"]
    else:
        write_text(os.path.join(out_dir, "tune.toml"), dump_spec(spec))

    pbar = tqdm(total=tune["steps"], initial=step, disable=not progress, desc="tune",
                dynamic_ncols=True)
    calls, first_step_s = 0, None
    while not done and step < tune["steps"]:
        if max_steps is not None and calls >= max_steps:
            break
        rng = np.random.default_rng([tune["seed"], step])
        idx = rng.choice(n_train, size=batch, replace=False)
        if calls == 0:  # the first call compiles (or loads the cached program)
            msg = f"compiling the tuner step for batch {batch}…"
            (tqdm.write(msg, file=sys.stderr) if progress else print(msg, file=sys.stderr))
        t_call = time.perf_counter()
        theta, opt_state, loss, _, finite = step_fn(
            theta, opt_state, _devices.take_rows(train.scenarios, idx), jnp.ones(batch),
            sharpness_at(tune, step), True)
        step += 1
        rec = {"step": step, "loss": _finite(loss), "sharpness": sharpness_at(tune, step - 1),
               "nonfinite_grad": int(not bool(finite))}  # _finite waits for the step
        if calls == 0:
            first_step_s = time.perf_counter() - t_call
        calls += 1
        nonfinite += rec["nonfinite_grad"]
        if step % tune["eval_every"] == 0 or step == tune["steps"]:
            obj, _, _, _ = _val.evaluate(step_fn, theta, opt_state, held.scenarios, n_held, batch)
            rec["heldout"] = _finite(np.mean(obj))
            if rec["heldout"] is not None and (best["heldout"] is None
                                               or rec["heldout"] < best["heldout"]):
                best = {"heldout": rec["heldout"], "step": step, "bad_evals": 0}
                best_theta = theta
            else:
                best["bad_evals"] += 1
                if best["bad_evals"] >= tune["patience"]:
                    done = True
        history.append(rec)
        done = done or step >= tune["steps"]
        _ckpt.append_history(out_dir, rec)
        _ckpt.save(out_dir, spec.hash, step, done, best, nonfinite,
                   {"theta": theta, "opt_state": opt_state, "best_theta": best_theta})
        pbar.update(1)
        pbar.set_postfix(loss=f"{rec['loss']:.3f}" if rec["loss"] is not None else "nan",
                         heldout="-" if best["heldout"] is None else f"{best['heldout']:.3f}")
    pbar.close()
    if not done:
        raise Interrupted(step)

    tables = {}
    zero = init_theta(spec.names, cp0)

    def diff_tables(label, th):
        for part, job, n in (("train", train, n_train), ("heldout", held, n_held)):
            tables[f"{label}/differentiable/{part}"] = _val.table(
                job.names, *_val.evaluate(step_fn, th, opt_state, job.scenarios, n, batch))

    diff_tables("baseline", zero)
    base_held = tables["baseline/differentiable/heldout"]["objective_mean"]
    if best["heldout"] is None or base_held <= best["heldout"]:
        best_theta, best_step = zero, 0
    else:
        best_step = best["step"]
    diff_tables("tuned", best_theta)
    tuned_cp = apply_theta(cp0, best_theta)
    summary = {
        "job_hash": spec.hash,
        "tuned_parameters": spec.names,
        "steps_run": step,
        "best_step": best_step,
        "nonfinite_gradients": nonfinite,
        "loss_traces": TRACES["loss"] - traces0,
        "history": history,
        "yaw_limit": _report.knot_movement(cp0, tuned_cp),
    }
    alloc = "exact" if validate else "differentiable"
    if validate:
        tables.update(_val.validate_exact(spec, {"train": train, "heldout": held}, best_theta,
                                          sim_config))
        summary["allocator_gap"] = {
            lab: abs(tables[f"{lab}/exact/heldout"]["objective_mean"]
                     - tables[f"{lab}/differentiable/heldout"]["objective_mean"])
            for lab in ("baseline", "tuned")}
    b = tables[f"baseline/{alloc}/heldout"]["objective_mean"]
    t = tables[f"tuned/{alloc}/heldout"]["objective_mean"]
    summary["heldout_terms"] = _val.term_improvement(tables, alloc)
    passed = bool(t < b)
    rel = (b - t) / abs(b) if b else 0.0
    verdict = {
        "passed": passed,
        "validated_with": alloc,
        "message": (f"tuned controller {'improves' if passed else 'does NOT improve'} the "
                    f"held-out objective under the {alloc} allocator: {b:.4f} (baseline) -> "
                    f"{t:.4f} (tuned), {100 * rel:+.1f} %"),
    }
    summary["tables"] = tables
    summary["verdict"] = verdict
    summary["seconds"] = time.perf_counter() - t_start
    # this run's first step: the step program's compilation (or its load from the caches)
    # included, the one number a user sees of the compile time
    summary["first_step_seconds"] = first_step_s
    result = {
        "format": "tvsjax-tune-result",
        "version": 1,
        "finished": True,
        "controller": _report.controller_dict(tuned_cp),
        "baseline_controller": _report.controller_dict(cp0),
        "controller_static": _report.controller_static(tuned_cp),
        "provenance": {
            "package_version": __version__,
            "git_commit": _git_commit(),
            "config_hash": spec.hash,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        },
        "objective": {
            "train": tables["tuned/differentiable/train"]["objective_mean"],
            "heldout": tables["tuned/differentiable/heldout"]["objective_mean"],
            "baseline_heldout_exact": float(b) if validate else None,
            "tuned_heldout_exact": float(t) if validate else None,
        },
        "verdict": {"passed": passed, "message": verdict["message"]},
    }
    write_json(os.path.join(out_dir, "summary.json"), summary)
    _report.figures(out_dir, history, cp0, tuned_cp, held, sim_config)
    write_json(os.path.join(out_dir, "result.json"), result)
    return TuneResult(best_theta, tuned_cp, cp0, summary, result)
