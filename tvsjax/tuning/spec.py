"""The tune job: its TOML document parsed and validated into a `TuneSpec` (issue 5, 10).

Errors are `UserError`s naming the TOML key (`tune.steps`, `objective.yaw`, `train[0]`, ...).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from collections.abc import Mapping
from typing import Any

from tvsjax import config as _config
from tvsjax._errors import UserError

GROUPS: dict[str, tuple[str, ...]] = {
    "gains": ("p_gain", "i_gain", "t_gain"),
    "yaw_spline": ("yaw_rmax",),
    "yaw_friction": ("yaw_mu", "yaw_c"),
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
    "yaw_friction": False,
    "ku": True,
    "tire_scale": False,
    "controller_tire": False,
}

OBJECTIVE_DEFAULTS = {
    "yaw": 1.0,
    "target_understeer": 0.0025,
    "target_ay": 12.0,
    "sideslip": 1.0,
    "beta_limit": 0.10,
    "spin": 5.0,
    "chatter": 0.05,
    "energy": 0.1,
    "fallback": 1.0,
    "speed": 1.0,
    "lateral_acceleration": 0.0,
    "smoothness": 0.0,
}
"""Objective weights and the fixed targets (`tvsjax.tuning.objective` documents each term)."""

GRADIENTS = {
    "frozen_jacobian": "the derivative of the plant's W-method with W held constant "
    "(`Ros2(frozen_jacobian=True)`, `dynamics.linearise`): no second-order AD through the "
    "tire's tangents; the loss is the same number, its gradient measured 0.2 % (2-norm) off the "
    "exact one on the scaling benchmark's turns and 1-4 % per component on the plant's "
    "gradient test, in 0.5-0.7 of the exact gradient's time (docs/timings.md, session 10); at "
    "the limit further off: 2.6 % (2-norm; i_gain 16 %) on the default job's two binding runs "
    "at 3 s, twice the exact value on a 10 s path-following skidpad (session 17)",
    "exact": "the exact derivative of the discrete map that is run (W differentiated too)",
}
"""`tune.gradient`: which derivative of the training loss the tuner descends."""

TARGET_KEYS = ("target_understeer", "target_ay", "beta_limit")
"""Objective keys that are targets (job-stated constants), not weights."""

TUNE_DEFAULTS = {
    "steps": 30,
    "learning_rate": 0.05,
    "warmup_steps": 3,
    "clip_norm": 1.0,
    "batch_size": 4,
    "eval_every": 5,
    "patience": 4,
    "seed": 0,
    "sharpness_start": 8.0,
    "sharpness_end": 64.0,
    "cvar_level": 0.1,
    "cvar_weight": 0.0,
    "gradient": "frozen_jacobian",
}

DEFAULT_TOML = """\
# tvsjax tune job (defaults: the PER22 car; see tvsjax.tuning.objective for each term)
[tune]
steps = 24              # optimisation steps
learning_rate = 0.06    # peak Adam step (relative change of each tuned value per step)
warmup_steps = 3
clip_norm = 1.0         # global-norm gradient clipping
batch_size = 3          # training scenarios per step (minibatch)
eval_every = 4          # held-out evaluation period [steps]
patience = 3            # early stopping after this many evaluations without improvement
seed = 0
sharpness_start = 8.0   # smooth yaw saturation n at step 0 (0: train with the hard clip)
sharpness_end = 64.0    # n at the last step (geometric annealing); validation: hard clip
cvar_level = 0.1        # robust aggregate: CVaR over the worst cvar_level of the minibatch
cvar_weight = 0.0       # training loss = mean + cvar_weight * CVaR (0: nominal tuning)
gradient = "frozen_jacobian"  # or "exact": see GRADIENTS in tvsjax.tuning.spec

[tune.params]           # groups of ControllerParams fields to tune
gains = true            # P, I, T
yaw_spline = true       # yaw_rmax (PER's table form; knots fixed)
yaw_friction = false    # yaw_mu, yaw_c (friction form c*mu(V)*g/V; controller.yaw_form)
ku = true               # K_u of the yaw reference
tire_scale = false      # mu_factor_y, mu_factor_x
controller_tire = false # the controller's tire-fit coefficients

[objective]             # weights, and the FIXED targets the tuned controller is judged against
yaw = 1.0               # RMS(r - r_target) / 0.05 rad/s, r_target from the reference vehicle
target_understeer = 0.0025  # reference single-track K [s^2/m] (0.025 rad/g: a linear FS value)
target_ay = 12.0        # lateral-acceleration budget of the reference [m/s^2] on a mu=1 road
sideslip = 1.0          # (max(0, beta_peak - beta_limit) / 0.05 rad)^2
beta_limit = 0.10       # [rad]
spin = 5.0              # 1 if the run spun out (|beta| > 0.5 rad or |r| > 4 rad/s)
chatter = 0.05          # torque_chatter / 1000 N*m/s
energy = 0.1            # battery energy over the manoeuvre / 10 kJ
fallback = 1.0          # fraction of non-optimal allocation steps
speed = 1.0             # RMS speed deficit below the driver's target [m/s]
lateral_acceleration = 0.0   # reward: - a_y,peak / 10 m/s^2
smoothness = 0.0        # spline smoothness penalty on second differences of log r_max

[simulation]
duration = 3.0

[controller]
preset = "tvsjax"       # PER22, loss-aware power row at free-rolling wheel speeds (no fighting)

[[train]]
kind = "constant_velocity_turn"
speed = [10.0, 13.0, 16.0]
steer_deg = 120.0
t_ramp = 0.5
duration = 3.0

[[train]]
kind = "step_steer"
speed = 12.0
steer_deg = 90.0
t_step = 0.5
duration = 3.0

[[train]]
kind = "sine_steer"
speed = 10.0
steer_deg = 60.0
freq = 0.5
t_start = 0.5
duration = 3.0

[[train]]
name = "cvt_lowgrip"
kind = "constant_velocity_turn"
speed = 10.0
steer_deg = 90.0
t_ramp = 0.5
duration = 3.0
car.mu_road = 0.5

[[heldout]]
kind = "constant_velocity_turn"
speed = [11.5, 14.5]
steer_deg = 110.0
t_ramp = 0.5
duration = 3.0

[[heldout]]
kind = "step_steer"
speed = 15.0
steer_deg = 60.0
t_step = 0.5
duration = 3.0

[[heldout]]
name = "cvt_lowgrip"
kind = "constant_velocity_turn"
speed = 12.0
steer_deg = 80.0
t_ramp = 0.5
duration = 3.0
car.mu_road = 0.6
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
        "sharpness_start": (0.0, 1e4, False),
        "sharpness_end": (0.0, 1e4, False),
        "cvar_level": (1e-3, 1.0, False),
        "cvar_weight": (0.0, 1e3, False),
    }
    if "gradient" in t:
        g = t.pop("gradient")
        if not isinstance(g, str) or g not in GRADIENTS:
            raise UserError(f"tune.gradient: expected one of {', '.join(map(repr, GRADIENTS))}, "
                            f"got {g!r}")
        tune["gradient"] = g
    for k, v in t.items():
        if k not in limits:
            raise UserError(f"tune.{k}: unknown key; allowed: {', '.join(limits)}, gradient, "
                            "params")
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
    if (tune["sharpness_start"] > 0) != (tune["sharpness_end"] > 0):
        raise UserError("tune.sharpness_start, tune.sharpness_end: both > 0 (smooth yaw "
                        "saturation annealed between them) or both 0 (hard clip)")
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
    form = sets["train"].controller.get("yaw_form") or _preset_form(
        sets["train"].controller.get("preset", "per22"))
    if groups["yaw_spline"] and form == "friction":
        raise UserError("tune.params.yaw_spline: the controller uses the friction form "
                        "(controller.yaw_form = 'friction'); tune yaw_friction instead")
    if groups["yaw_friction"] and form != "friction":
        raise UserError("tune.params.yaw_friction: the controller uses PER's table form; set "
                        "controller.yaw_form = 'friction' (or tune yaw_spline)")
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


def _preset_form(name: str) -> str:
    from tvsjax.controller import PRESETS

    return PRESETS.get(name, {}).get("yaw_form", "table")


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
