r"""Gradient-based tuning of the PER22 controller through the closed loop (issue 5).

The job: minimise a weighted objective of closed-loop KPIs over a training set of scenarios
with optax, by gradients through the whole simulation (`tvsjax.simulate`, differentiable
allocator); watch a held-out set; then validate PER's baseline and the tuned controller with
the EXACT allocator (qpsolvers) and give a verdict.

## Tunable parameters and their transforms

Each group is switched on or off in `[tune.params]`:

| group | ControllerParams fields | default |
|---|---|---|
| `gains` | `p_gain`, `i_gain`, `t_gain` (P, I, T of TVS_SPEC 6) | on |
| `yaw_spline` | `yaw_rmax` (values of the friction-limited yaw-rate spline; knots fixed) | on |
| `ku` | `ku` (K_u of the yaw reference, TVS_SPEC 6) | on |
| `tire_scale` | `mu_factor_y`, `mu_factor_x` (the controller's tire-estimate scale factors) | off |
| `controller_tire` | the controller's tire fit (jointly with the rest): `tire.kx_coef`, | off |
|  | `tire.mux_coef`, `tire.muy_coef`, `tire.c_val`, `tire.r_coef` | |

The controller's tire fit can also be tuned ALONE against vehicle data: `vehicle_tire_data`
turns simulated (or logged) runs into tire samples and `fit_controller_tire` fits the model
to them with `tvsjax.tiredata.fit`'s gradient fit.

**Transform:** every tuned value is $v = v_{PER}\,e^{\theta}$ elementwise, with the
unconstrained $\theta$ starting at 0. Positive quantities (gains, spline values, K_u, scale
factors, μ and stiffnesses) stay positive, negative polynomial coefficients keep their sign, a
step of Adam is a relative change, and exported values are $v$ itself in the controller's own
units. The optional spline smoothness penalty is $w\sum_i(\Delta^2\log r_{max,i})^2$.

## Objective

Per scenario, with the KPIs of `tvsjax.kpis` (weights in `[objective]`, defaults below):

$$J = w_{yaw}\frac{\mathrm{yaw\_rms}}{0.05}
  + w_{\beta}\Big(\frac{\max(0,\beta_{peak}-\beta_{lim})}{0.05}\Big)^2
  + w_{chat}\frac{\mathrm{chatter}}{1000} + w_{fb}\,\mathrm{fallback}
  + w_{v}\frac{\mathrm{speed\_deficit}}{1\,\mathrm{m/s}} - w_{ay}\frac{a_{y,peak}}{10}$$

`speed_deficit` is the RMS of max(0, target speed − speed) after the manoeuvre's event, where the
driver tracks a speed (pedal not overridden): it rewards holding the commanded speed through
the manoeuvre (a performance term: PER's K_u = 0.24/g makes the TV car give speed away above
8 m/s). Defaults: w_yaw = 1, w_β = 1 with β_lim = 0.10 rad, w_chat = 0.05, w_fb = 1,
w_v = 1, w_ay = 0. The training objective is the mean over the minibatch plus the smoothness
penalty; the held-out objective is the mean over the held-out set.

Default scenario set (4 s each, the PER22 car): training — constant-velocity turns (60°
steering-wheel angle) at 8, 12 and 16 m/s, a step steer (45°) at 12 m/s, a sine steer (30°,
0.5 Hz) at 10 m/s and a constant-velocity turn at 10 m/s on a low-grip road (`mu_road` 0.5);
held out — constant-velocity turns at 10 and 14 m/s, a step steer (30°) at 15 m/s and a sine
steer (30°, 0.7 Hz) at 12 m/s. Speeds and frictions a Formula Student car meets on an
autocross course.

## Optimisation

Adam (optax) with global-norm gradient clipping, a warm-up + cosine-decay learning rate and
`optax.apply_if_finite` (a non-finite gradient skips the update and is counted). Each step
draws a minibatch of training scenarios with a NumPy generator seeded by (seed, step), so a
resumed job draws the same minibatches. The loss-and-gradient function is jitted once for the
minibatch shape and reused for the held-out evaluation (padded chunks with zero weight), so
the job compiles it once (`trace_count` in the summary). Every `eval_every` steps the
held-out objective is evaluated; the best parameters so far are kept; training stops early
after `patience` evaluations without improvement. A checkpoint (parameters, optimiser state,
step, history, best) is written atomically after every step; `--resume` continues from it and
reaches the same result as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import subprocess
import time
import tomllib
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from tvsjax import config as _config
from tvsjax import manoeuvres as _man
from tvsjax import params as _params
from tvsjax import simulate as _sim
from tvsjax._errors import UserError
from tvsjax._io import write_json, write_text
from tvsjax._version import __version__
from tvsjax.controller import Allocation, ControllerParams

GROUPS: dict[str, tuple[str, ...]] = {
    "gains": ("p_gain", "i_gain", "t_gain"),
    "yaw_spline": ("yaw_rmax",),
    "ku": ("ku",),
    "tire_scale": ("mu_factor_y", "mu_factor_x"),
    "controller_tire": (
        "tire.kx_coef",
        "tire.mux_coef",
        "tire.muy_coef",
        "tire.c_val",
        "tire.r_coef",
    ),
}
DEFAULT_GROUPS = {
    "gains": True,
    "yaw_spline": True,
    "ku": True,
    "tire_scale": False,
    "controller_tire": False,
}

OBJECTIVE_DEFAULTS = {
    "yaw": 1.0,
    "sideslip": 1.0,
    "beta_limit": 0.10,
    "chatter": 0.05,
    "fallback": 1.0,
    "speed": 1.0,
    "lateral_acceleration": 0.0,
    "smoothness": 0.0,
}

TUNE_DEFAULTS = {
    "steps": 30,
    "learning_rate": 0.05,
    "warmup_steps": 3,
    "clip_norm": 1.0,
    "batch_size": 4,
    "eval_every": 5,
    "patience": 4,
    "seed": 0,
}

DEFAULT_TOML = """\
# tvsjax tune job (defaults: the PER22 car and controller; see tvsjax.tune for the meaning)
[tune]
steps = 30              # optimisation steps
learning_rate = 0.05    # peak Adam step (relative change of each tuned value per step)
warmup_steps = 3
clip_norm = 1.0         # global-norm gradient clipping
batch_size = 4          # training scenarios per step (minibatch)
eval_every = 5          # held-out evaluation period [steps]
patience = 4            # early stopping after this many evaluations without improvement
seed = 0

[tune.params]           # groups of ControllerParams fields to tune
gains = true            # P, I, T
yaw_spline = true       # yaw_rmax (knots fixed)
ku = true               # K_u of the yaw reference
tire_scale = false      # mu_factor_y, mu_factor_x
controller_tire = false # the controller's tire-fit coefficients

[objective]             # weights of the per-scenario objective
yaw = 1.0               # yaw_rms / 0.05 rad/s
sideslip = 1.0          # (max(0, beta_peak - beta_limit) / 0.05 rad)^2
beta_limit = 0.10       # [rad]
chatter = 0.05          # torque_chatter / 1000 N*m/s
fallback = 1.0          # fraction of non-optimal allocation steps
speed = 1.0             # RMS speed deficit below the driver's target [m/s]
lateral_acceleration = 0.0   # reward: - a_y,peak / 10 m/s^2
smoothness = 0.0        # spline smoothness penalty on second differences of log r_max

[simulation]
duration = 4.0

[[train]]
kind = "constant_velocity_turn"
speed = [8.0, 12.0, 16.0]
steer_deg = 60.0
t_ramp = 0.5
duration = 4.0

[[train]]
kind = "step_steer"
speed = 12.0
steer_deg = 45.0
t_step = 0.5
duration = 4.0

[[train]]
kind = "sine_steer"
speed = 10.0
steer_deg = 30.0
freq = 0.5
t_start = 0.5
duration = 4.0

[[train]]
name = "cvt_lowgrip"
kind = "constant_velocity_turn"
speed = 10.0
steer_deg = 60.0
t_ramp = 0.5
duration = 4.0
car.mu_road = 0.5

[[heldout]]
kind = "constant_velocity_turn"
speed = [10.0, 14.0]
steer_deg = 60.0
t_ramp = 0.5
duration = 4.0

[[heldout]]
kind = "step_steer"
speed = 15.0
steer_deg = 30.0
t_step = 0.5
duration = 4.0

[[heldout]]
kind = "sine_steer"
speed = 12.0
steer_deg = 30.0
freq = 0.7
t_start = 0.5
duration = 4.0
"""


# --- the job specification --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A validated tuning job."""

    tune: Mapping[str, Any]
    groups: Mapping[str, bool]
    objective: Mapping[str, float]
    train: _config.Config
    heldout: _config.Config
    document: Mapping[str, Any]
    source: str = "tune job"

    @property
    def names(self) -> list[str]:
        """Dotted ControllerParams names that are tuned."""
        return [n for g, on in self.groups.items() if on for n in GROUPS[g]]

    @property
    def hash(self) -> str:
        """Hash of the resolved job (identifies a run directory's job)."""
        text = json.dumps(self.document, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _num(v, key, lo=None, hi=None, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise UserError(f"{key}: expected a number, got {v!r}")
    if integer and int(v) != v:
        raise UserError(f"{key}: expected an integer, got {v!r}")
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise UserError(f"{key} = {v} is outside the allowed range [{lo}, {hi}]")
    return int(v) if integer else float(v)


def parse_spec(doc: Mapping[str, Any], source: str = "tune job") -> TuneSpec:
    """Validate a tune document (dict from TOML). Errors name the key (`tune.steps`, ...)."""
    try:
        return _parse_spec(doc, source)
    except UserError as exc:
        msg = str(exc)
        raise UserError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _parse_spec(doc, source):
    allowed = ("tune", "objective", "simulation", "car", "controller", "driver", "train", "heldout")
    for k in doc:
        if k not in allowed:
            raise UserError(f"[{k}]: unknown section; allowed: {', '.join(allowed)}")
    t = dict(doc.get("tune", {}))
    groups_in = t.pop("params", {})
    tune = dict(TUNE_DEFAULTS)
    limits = {
        "steps": (1, 100_000, True),
        "learning_rate": (1e-6, 1.0, False),
        "warmup_steps": (0, 100_000, True),
        "clip_norm": (1e-6, 1e6, False),
        "batch_size": (1, 4096, True),
        "eval_every": (1, 100_000, True),
        "patience": (1, 100_000, True),
        "seed": (0, 2**31 - 1, True),
    }
    for k, v in t.items():
        if k not in limits:
            raise UserError(f"tune.{k}: unknown key; allowed: {', '.join(limits)}, params")
        lo, hi, integer = limits[k]
        tune[k] = _num(v, f"tune.{k}", lo, hi, integer)
    groups = dict(DEFAULT_GROUPS)
    if not isinstance(groups_in, Mapping):
        raise UserError("tune.params: expected a table of group = true/false")
    for k, v in groups_in.items():
        if k not in GROUPS:
            raise UserError(f"tune.params.{k}: unknown group; allowed: {', '.join(GROUPS)}")
        if not isinstance(v, bool):
            raise UserError(f"tune.params.{k}: expected true or false, got {v!r}")
        groups[k] = v
    if not any(groups.values()):
        raise UserError("tune.params: every group is off; switch at least one on")
    objective = dict(OBJECTIVE_DEFAULTS)
    for k, v in dict(doc.get("objective", {})).items():
        if k not in OBJECTIVE_DEFAULTS:
            raise UserError(f"objective.{k}: unknown key; allowed: {', '.join(OBJECTIVE_DEFAULTS)}")
        objective[k] = _num(v, f"objective.{k}", 0.0, 1e6)
    shared = {k: doc[k] for k in ("simulation", "car", "controller", "driver") if k in doc}
    sim = dict(shared.get("simulation", {}))
    if sim.get("allocation", "differentiable") != "differentiable":
        raise UserError(
            "simulation.allocation: tuning trains through the differentiable allocator; "
            "remove the key (validation uses the exact allocator automatically)"
        )
    shared["simulation"] = sim
    sets = {}
    for part in ("train", "heldout"):
        tables = doc.get(part)
        if not tables:
            raise UserError(f"{part}: no [[{part}]] scenario tables; add at least one")
        try:
            sets[part] = _config.parse_config({**shared, "scenario": tables}, source=part)
        except UserError as exc:
            raise UserError(str(exc).replace("scenario[", f"{part}[")) from None
    if sets["train"].simulation.duration != sets["heldout"].simulation.duration:
        raise UserError(
            "simulation.duration: the training and held-out manoeuvres must share one simulated "
            "duration; set [simulation] duration to the longest manoeuvre of both"
        )
    if tune["batch_size"] > len(sets["train"].runs):
        raise UserError(
            f"tune.batch_size = {tune['batch_size']} is larger than the training set "
            f"({len(sets['train'].runs)} runs)"
        )
    resolved = {
        "tune": {**tune, "params": groups},
        "objective": objective,
        "train": _config.to_document(sets["train"]),
        "heldout": _config.to_document(sets["heldout"]),
    }
    return TuneSpec(tune, groups, objective, sets["train"], sets["heldout"], resolved, source)


def default_spec() -> TuneSpec:
    return parse_spec(tomllib.loads(DEFAULT_TOML), source="default tune job")


def load_spec(path: str | os.PathLike) -> TuneSpec:
    """Read and validate a tune job file (`UserError` for a missing file, bad TOML, bad keys)."""
    return parse_spec(_config.load_document(path), source=os.fspath(path))


# --- parameters -------------------------------------------------------------------------------


def init_theta(names, cp: ControllerParams) -> dict[str, jax.Array]:
    """θ = 0 for every tuned leaf (v = v_PER·e^θ)."""
    return {n: jnp.zeros_like(jnp.asarray(_params.get(cp, n))) for n in names}


def apply_theta(cp: ControllerParams, theta: Mapping[str, jax.Array], base=None):
    """ControllerParams with each tuned leaf v = v_base·e^θ (`base` defaults to `cp`)."""
    base = cp if base is None else base
    for n, th in theta.items():
        cp = _params.set(cp, n, _params.get(base, n) * jnp.exp(th))
    return cp


# --- objective --------------------------------------------------------------------------------


def _speed_deficit(res: _sim.SimResult, man: _man.Manoeuvre) -> jax.Array:
    tr = res.trace
    speed = jnp.hypot(tr.vx, tr.vy)
    _, pw = jax.vmap(lambda t: _man.pedal_at(man, t))(tr.t)
    w = (tr.t >= man.t_event) * (tr.t <= man.duration) * (1.0 - pw)
    deficit = jnp.maximum(tr.target_speed - speed, 0.0)
    return jnp.sqrt(jnp.sum(w * deficit**2) / jnp.maximum(jnp.sum(w), 1.0) + 1e-12)


def scenario_objective(res: _sim.SimResult, man: _man.Manoeuvre, w: Mapping[str, float]):
    """Per-scenario objective terms (dict) and their weighted sum (module docstring)."""
    k = res.kpis
    terms = {
        "yaw": k["yaw_rms"] / 0.05,
        "sideslip": (jnp.maximum(k["beta_peak"] - w["beta_limit"], 0.0) / 0.05) ** 2,
        "chatter": k["torque_chatter"] / 1000.0,
        "fallback": k["fallback_fraction"],
        "speed": _speed_deficit(res, man),
        "lateral_acceleration": -k["ay_peak"] / 10.0,
    }
    total = sum(w[name] * v for name, v in terms.items())
    return total, terms


def _smoothness(theta, cp_base, weight):
    if weight == 0 or "yaw_rmax" not in theta:
        return 0.0
    logr = jnp.log(cp_base.yaw_rmax) + theta["yaw_rmax"]
    return weight * jnp.sum(jnp.diff(logr, n=2) ** 2)


TRACES = {"loss": 0}
"""How often the loss-and-gradient function has been traced (compiled) in this process."""


def _loss(theta, scenarios, weights, sim_config, objective):
    TRACES["loss"] += 1
    w = dict(objective)

    def one(s):
        cp = apply_theta(s.controller, theta)
        res = _sim.simulate(eqx.tree_at(lambda q: q.controller, s, cp), sim_config)
        total, terms = scenario_objective(res, s.manoeuvre, w)
        return total, terms, res.kpis, res.status

    total, terms, kpis, status = jax.vmap(one)(scenarios)
    mean = jnp.sum(weights * total) / jnp.maximum(jnp.sum(weights), 1e-12)
    base = jax.tree.map(lambda a: a[0], scenarios.controller)
    reg = _smoothness(theta, base, w["smoothness"])
    aux = {"objective": total, "terms": terms, "kpis": kpis, "status": status}
    return mean + reg, aux


_loss_and_grad_jit = eqx.filter_jit(eqx.filter_value_and_grad(_loss, has_aux=True))


def make_loss(spec: TuneSpec, sim_config: _sim.SimConfig):
    """The jitted ((loss, aux), grad) function of θ for a batch of scenarios with weights.

    Signature: `f(theta, scenarios, weights) -> ((loss, aux), grad)`; `aux` holds per-scenario
    objectives, terms and KPIs. It is one module-level `equinox.filter_jit` function (the
    configuration and objective weights are static, hashed arguments), so every job with the
    same shapes and settings in a process shares one compilation (`TRACES` counts them)."""
    objective = tuple(sorted(spec.objective.items()))

    def f(theta, scenarios, weights):
        return _loss_and_grad_jit(theta, scenarios, weights, sim_config, objective)

    return f


# --- running ----------------------------------------------------------------------------------


def _take(tree, idx):
    return jax.tree.map(lambda a: a[np.asarray(idx)], tree)


def _chunks(n, size):
    """Index chunks of exactly `size` (the last padded by repeating index 0) and weights."""
    out = []
    for s in range(0, n, size):
        idx = list(range(s, min(n, s + size)))
        wts = [1.0] * len(idx) + [0.0] * (size - len(idx))
        idx += [0] * (size - len(idx))
        out.append((np.asarray(idx), np.asarray(wts)))
    return out


def evaluate(f, theta, scenarios, n, batch):
    """Objective per scenario (NumPy) and KPIs of a whole set, in padded chunks."""
    objs, kpis, statuses = [], [], []
    for idx, wts in _chunks(n, batch):
        (_, aux), _ = f(theta, _take(scenarios, idx), jnp.asarray(wts))
        keep = wts > 0
        objs.append(np.asarray(aux["objective"])[keep])
        kpis.append({k: np.asarray(v)[keep] for k, v in aux["kpis"].items()})
        statuses.append(np.asarray(aux["status"])[keep])
    obj = np.concatenate(objs)
    kp = {k: np.concatenate([d[k] for d in kpis]) for k in kpis[0]}
    return obj, kp, np.concatenate(statuses)


def make_optimizer(tune: Mapping[str, Any]):
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.1 * tune["learning_rate"],
        peak_value=tune["learning_rate"],
        warmup_steps=max(tune["warmup_steps"], 0),
        decay_steps=max(tune["steps"], tune["warmup_steps"] + 1),
        end_value=0.1 * tune["learning_rate"],
    )
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(tune["clip_norm"]), optax.adam(schedule)),
        max_consecutive_errors=1_000_000,
    )


def _tolist(tree):
    return jax.tree.map(lambda a: np.asarray(a).tolist(), tree)


def _checkpoint_doc(spec, step, theta, opt_state, best, history, done):
    leaves = [np.asarray(x) for x in jax.tree.leaves(opt_state)]
    return {
        "format": "tvsjax-tune-checkpoint",
        "version": 1,
        "job_hash": spec.hash,
        "step": step,
        "done": done,
        "theta": _tolist(dict(theta)),
        "opt_state": [
            {"dtype": str(x.dtype), "shape": list(x.shape), "value": x.tolist()} for x in leaves
        ],
        "best": best,
        "history": history,
    }


def _restore(doc, spec, theta0, opt_state0, path):
    if doc.get("format") != "tvsjax-tune-checkpoint":
        raise UserError(f"{path}: not a tvsjax tune checkpoint")
    if doc.get("job_hash") != spec.hash:
        raise UserError(
            f"{path}: this run directory holds another job's checkpoint (job hash "
            f"{doc.get('job_hash')}, this job {spec.hash}); use a new --out directory or the "
            "same job file"
        )
    theta = {k: jnp.asarray(v, dtype=theta0[k].dtype) for k, v in doc["theta"].items()}
    if set(theta) != set(theta0):
        raise UserError(f"{path}: checkpoint parameters {sorted(theta)} != job's {sorted(theta0)}")
    leaves0, treedef = jax.tree.flatten(opt_state0)
    saved = doc["opt_state"]
    if len(saved) != len(leaves0):
        raise UserError(f"{path}: optimiser state does not match this job")
    leaves = [
        jnp.asarray(np.asarray(s["value"], dtype=s["dtype"]).reshape(s["shape"])) for s in saved
    ]
    return theta, jax.tree.unflatten(treedef, leaves)


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


@dataclasses.dataclass
class TuneResult:
    """What `run` returns (also written to the run directory)."""

    theta: dict
    controller: ControllerParams
    baseline: ControllerParams
    summary: dict
    result: dict


def run(
    spec: TuneSpec,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    progress: bool = True,
    max_steps: int | None = None,
    validate: bool = True,
) -> TuneResult:
    """Run (or resume) a tuning job into `out_dir`. `max_steps` stops after that many steps
    in this call (for tests of interruption); `validate` runs the exact-allocator check."""
    from tqdm.auto import tqdm

    out_dir = os.fspath(out_dir)
    ckpt_path = os.path.join(out_dir, "checkpoint.json")
    if os.path.exists(ckpt_path) and not resume:
        raise UserError(
            f"{out_dir}: holds a tuning checkpoint; pass --resume to continue it or "
            "choose another --out"
        )
    if resume and not os.path.exists(ckpt_path):
        raise UserError(f"{out_dir}: nothing to resume (no checkpoint.json)")
    os.makedirs(out_dir, exist_ok=True)

    t_start = time.perf_counter()
    train = _config.build_job(spec.train)
    held = _config.build_job(spec.heldout)
    sim_config = train.sim_config
    tune = spec.tune
    batch = tune["batch_size"]
    n_train, n_held = len(train.names), len(held.names)
    cp0 = jax.tree.map(lambda a: a[0], train.scenarios.controller)
    theta = init_theta(spec.names, cp0)
    opt = make_optimizer(tune)
    opt_state = opt.init(theta)
    f = make_loss(spec, sim_config)
    traces0 = TRACES["loss"]

    history: list[dict] = []
    best = {"heldout": None, "step": 0, "theta": _tolist(theta), "bad_evals": 0}
    step = 0
    done = False
    if resume:
        with open(ckpt_path, encoding="utf-8") as fh:
            doc = json.load(fh)
        theta, opt_state = _restore(doc, spec, theta, opt_state, ckpt_path)
        step, best, history, done = doc["step"], doc["best"], doc["history"], doc["done"]
    else:
        write_text(os.path.join(out_dir, "tune.toml"), dump_spec(spec))

    nonfinite = sum(h.get("nonfinite_grad", 0) for h in history)
    pbar = tqdm(
        total=tune["steps"], initial=step, disable=not progress, desc="tune", dynamic_ncols=True
    )
    calls = 0
    while not done and step < tune["steps"]:
        if max_steps is not None and calls >= max_steps:
            break
        rng = np.random.default_rng([tune["seed"], step])
        idx = rng.choice(n_train, size=batch, replace=False)
        (loss, aux), grad = f(theta, _take(train.scenarios, idx), jnp.ones(batch))
        finite = all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grad))
        updates, opt_state = opt.update(grad, opt_state, theta)
        theta = optax.apply_updates(theta, updates)
        step += 1
        calls += 1
        rec = {"step": step, "loss": float(loss), "nonfinite_grad": int(not finite)}
        nonfinite += int(not finite)
        if step % tune["eval_every"] == 0 or step == tune["steps"]:
            obj, _, _ = evaluate(f, theta, held.scenarios, n_held, batch)
            rec["heldout"] = float(np.mean(obj))
            if best["heldout"] is None or rec["heldout"] < best["heldout"]:
                best = {
                    "heldout": rec["heldout"],
                    "step": step,
                    "theta": _tolist(theta),
                    "bad_evals": 0,
                }
            else:
                best["bad_evals"] += 1
                if best["bad_evals"] >= tune["patience"]:
                    done = True
        history.append(rec)
        done = done or step >= tune["steps"]
        write_json(ckpt_path, _checkpoint_doc(spec, step, theta, opt_state, best, history, done))
        pbar.update(1)
        pbar.set_postfix(
            loss=f"{rec['loss']:.3f}",
            heldout="-" if best["heldout"] is None else f"{best['heldout']:.3f}",
        )
    pbar.close()
    if not done:
        raise Interrupted(step)

    # the baseline (θ = 0) tables first: its held-out objective also decides whether the
    # tuned parameters are kept at all (the initial ones count as a candidate)
    tables = {}
    zero = init_theta(spec.names, cp0)

    def diff_tables(label, th):
        for part, job, n in (("train", train, n_train), ("heldout", held, n_held)):
            obj, kp, st = evaluate(f, th, job.scenarios, n, batch)
            tables[f"{label}/differentiable/{part}"] = _table(job.names, obj, kp, st)

    diff_tables("baseline", zero)
    base_held = tables["baseline/differentiable/heldout"]["objective_mean"]
    if best["heldout"] is None or base_held <= best["heldout"]:
        best_theta, best_step = zero, 0
    else:
        best_theta = {k: jnp.asarray(v, dtype=theta[k].dtype) for k, v in best["theta"].items()}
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
        "seconds": time.perf_counter() - t_start,
    }
    if validate:
        tables.update(_validate_exact(spec, train, held, best_theta, sim_config))
        b = tables["baseline/exact/heldout"]["objective_mean"]
        t = tables["tuned/exact/heldout"]["objective_mean"]
    else:
        b = tables["baseline/differentiable/heldout"]["objective_mean"]
        t = tables["tuned/differentiable/heldout"]["objective_mean"]
    passed = bool(t < b)
    rel = (b - t) / abs(b) if b else 0.0
    verdict = {
        "passed": passed,
        "validated_with": "exact" if validate else "differentiable",
        "message": (
            f"tuned controller {'improves' if passed else 'does NOT improve'} the held-out "
            f"objective under the {'exact' if validate else 'differentiable'} allocator: "
            f"{b:.4f} (PER baseline) -> {t:.4f} (tuned), {100 * rel:+.1f} %"
        ),
    }
    if validate:
        summary["allocator_gap"] = {
            lab: abs(
                tables[f"{lab}/exact/heldout"]["objective_mean"]
                - tables[f"{lab}/differentiable/heldout"]["objective_mean"]
            )
            for lab in ("baseline", "tuned")
        }
    summary["tables"] = tables
    summary["verdict"] = verdict
    result = {
        "format": "tvsjax-tune-result",
        "version": 1,
        "finished": True,
        "controller": controller_dict(tuned_cp),
        "baseline_controller": controller_dict(cp0),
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
    _reports(out_dir, spec, history, cp0, tuned_cp, train, held, sim_config)
    write_json(os.path.join(out_dir, "result.json"), result)
    return TuneResult(best_theta, tuned_cp, cp0, summary, result)


class Interrupted(Exception):
    """`run` stopped (after `max_steps` in this call) before the job finished; resume it."""

    def __init__(self, step):
        super().__init__(f"stopped after step {step}; resume with --resume")
        self.step = step


def _plain(a) -> Any:
    """A leaf as plain Python numbers; float32 values by their shortest float32 decimal
    (so PER's 3.461 stays 3.461 instead of 3.4609999656677246)."""
    a = np.asarray(a)
    if a.dtype == np.float32:
        return np.asarray([float(str(x)) for x in a.ravel()]).reshape(a.shape).tolist()
    return a.tolist()


def controller_dict(cp: ControllerParams) -> dict[str, Any]:
    """Every ControllerParams leaf by dotted name, as plain numbers/lists."""
    return {n: _plain(_params.get(cp, n)) for n in _params.leaf_names(cp)}


def _table(names, obj, kpis, status):
    return {
        "names": list(names),
        "objective": [float(x) for x in obj],
        "objective_mean": float(np.mean(obj)),
        "status": [int(s) for s in status],
        "kpis": {k: [float(x) for x in v] for k, v in kpis.items()},
    }


@eqx.filter_jit
def _objective_set(scenarios, theta, sim_config, objective):
    """Objective, KPIs and status of a batch (forward only) under `sim_config`."""
    w = dict(objective)

    def one(s):
        cp = apply_theta(s.controller, theta)
        res = _sim.simulate(eqx.tree_at(lambda q: q.controller, s, cp), sim_config)
        total, _ = scenario_objective(res, s.manoeuvre, w)
        return total, res.kpis, res.status

    return jax.vmap(one)(scenarios)


def _validate_exact(spec, train, held, best_theta, sim_config):
    """Baseline and tuned controllers under the exact qpsolvers allocator (host callback)."""
    cfg = dataclasses.replace(sim_config, allocation=Allocation.EXACT)
    objective = tuple(sorted(spec.objective.items()))
    out = {}
    zero = {k: jnp.zeros_like(v) for k, v in best_theta.items()}
    for label, th in (("baseline", zero), ("tuned", best_theta)):
        for part, job in (("train", train), ("heldout", held)):
            obj, kp, st = _objective_set(job.scenarios, th, cfg, objective)
            out[f"{label}/exact/{part}"] = _table(
                job.names,
                np.asarray(obj),
                {k: np.asarray(v) for k, v in kp.items()},
                np.asarray(st),
            )
    return out


@eqx.filter_jit
def _traces(scenarios, sim_config):
    return jax.vmap(lambda s: _sim.simulate(s, sim_config))(scenarios).trace


def _reports(out_dir, spec, history, cp0, cp1, train, held, sim_config):
    """Loss history, spline before/after, and before/after yaw-rate time series."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tvsjax._io import save_figure
    from tvsjax.controller import yaw_rate_limit

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot([h["step"] for h in history], [h["loss"] for h in history], label="training")
    ev = [h for h in history if "heldout" in h]
    ax.plot([h["step"] for h in ev], [h["heldout"] for h in ev], "o-", label="held-out")
    ax.set_xlabel("step")
    ax.set_ylabel("objective")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("Tuning loss")
    save_figure(fig, os.path.join(out_dir, "loss_history.png"), dpi=110)

    v = np.linspace(0.0, float(cp0.yaw_v[-1]), 200)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(v, np.asarray(yaw_rate_limit(cp0, v)), label="PER baseline")
    ax.plot(v, np.asarray(yaw_rate_limit(cp1, v)), label="tuned")
    ax.plot(np.asarray(cp0.yaw_v), np.asarray(cp0.yaw_rmax), "o", color="C0")
    ax.plot(np.asarray(cp1.yaw_v), np.asarray(cp1.yaw_rmax), "s", color="C1")
    ax.set_xlabel("speed [m/s]")
    ax.set_ylabel("r_max [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("Friction-limited yaw-rate spline")
    save_figure(fig, os.path.join(out_dir, "spline.png"), dpi=110)

    # representative scenarios: the first two held-out runs, before and after
    n = min(2, len(held.names))
    sc = _take(held.scenarios, np.arange(n))
    before = _traces(sc, sim_config)
    tuned = eqx.tree_at(lambda s: s.controller, sc, jax.tree.map(lambda a: jnp.stack([a] * n), cp1))
    after = _traces(tuned, sim_config)
    fig, axes = plt.subplots(n, 1, figsize=(8, 3.2 * n), squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        t = np.asarray(before.t[i])
        ax.plot(t, np.asarray(before.r[i]), label="baseline r")
        ax.plot(t, np.asarray(before.r_ref[i]), "--", lw=1, label="baseline r_ref")
        ax.plot(t, np.asarray(after.r[i]), label="tuned r")
        ax.plot(t, np.asarray(after.r_ref[i]), "--", lw=1, label="tuned r_ref")
        ax.set_title(held.names[i], fontsize=9)
        ax.set_ylabel("yaw rate [rad/s]")
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, os.path.join(out_dir, "timeseries_before_after.png"), dpi=110)


# --- the controller's tire fit alone, against vehicle data -------------------------------------


def vehicle_tire_data(res: _sim.SimResult, *, min_speed: float = 2.0):
    """Tire samples (`tvsjax.tiredata.ttc.TireData`) from simulated (or logged) vehicle runs.

    Every wheel at every controller step of every run in `res` (a `simulate_batch` result)
    becomes one sample: normal load, slip angle, slip ratio and the tire forces, in the
    project's conventions (TVS_SPEC 0), on the road the car drove on. Steps slower than
    `min_speed` [m/s] (standstill-regularised slips) are dropped."""
    from tvsjax.tiredata import ttc

    tr = res.trace
    speed = np.hypot(np.asarray(tr.vx), np.asarray(tr.vy))
    keep = np.broadcast_to((speed > min_speed)[..., None], np.shape(tr.fz)).ravel()
    col = {
        k: np.asarray(getattr(tr, k), dtype=np.float64).ravel()[keep]
        for k in ("fz", "fx", "fy", "alpha", "slip")
    }
    n = col["fz"].size
    z = np.zeros(n)
    t = np.broadcast_to(np.asarray(tr.t, np.float64)[..., None], np.shape(tr.fz)).ravel()[keep]
    info = ttc.RunInfo(
        file="<simulated vehicle runs>",
        tireid="plant",
        testid="closed loop",
        title="",
        run_type="unknown",
        units="SI",
        n_rows=n,
        n_dropped=int(keep.size - n),
        slip_channel="SL",
        fz_sign=1.0,
        alpha_sign=1.0,
        slip_sign=1.0,
    )
    return ttc.TireData(
        **col,
        camber=z,
        time=t,
        speed=np.repeat(speed.ravel(), 4)[keep],
        omega=z,
        pressure=z,
        mx=z,
        mz=z,
        loaded_radius=z,
        effective_radius=z,
        temp_surface=z,
        run=np.zeros(n, dtype=int),
        runs=(info,),
    )


def fit_controller_tire(data, start=None, *, steps: int = 1000, progress: bool = False):
    """Fit the controller's tire model ALONE to vehicle data (issue 5, item 2).

    `data`: a `TireData` (from `vehicle_tire_data` on simulated runs, or from logged
    vehicle data with the same columns); `start`: the starting `TireParams` (default PER22's
    Calspan fit). Runs the global gradient fit of `tvsjax.tiredata.fit` (optax, positive
    transforms). The data are on the road the car drove on, so the fitted tire already carries
    the road friction: use it with `mu_factor_y = mu_factor_x = 1`. Returns the fit result
    (`tirefit.GradientFit`: `.params`, `.loss` per step)."""
    from tvsjax.tire import TireParams
    from tvsjax.tiredata import fit as tirefit

    start = TireParams.per22() if start is None else start
    return tirefit.fit_gradient(data, start, steps=steps, progress=progress)


def dump_spec(spec: TuneSpec) -> str:
    """The resolved job as TOML (loadable with `load_spec`)."""
    import tomli_w

    doc = {"tune": dict(spec.document["tune"]), "objective": dict(spec.document["objective"])}
    train = spec.document["train"]
    for k in ("simulation", "car", "controller", "driver"):
        if train.get(k):
            doc[k] = train[k]
    doc["train"] = train["scenario"]
    doc["heldout"] = spec.document["heldout"]["scenario"]
    return tomli_w.dumps(doc)
