r"""The tuner's objective: closed-loop KPIs against FIXED, job-stated targets (issue 10).

Nothing the tuner changes may change what it is judged against, so the yaw-rate target is not
the controller's own r_ref (which moves with K_u and r_max) but a reference vehicle stated in
the job: a single-track car with the design understeer gradient K_ref
(`objective.target_understeer`, s²/m) and the lateral-acceleration budget a_budget
(`objective.target_ay`, m/s² on a μ = 1 road, scaled by the scenario's road friction):

$$r_{target} = \mathrm{clip}\big(\delta V/(L + K_{ref}V^2),\
  \pm\mu_{road}\,a_{budget}/V\big)$$

with δ the plant's mean front road-wheel angle and V its speed at each controller step (the
response the reference car would have to the same steering at the same speed; TVS_SPEC 6's
single-track gain). Per scenario, with the KPIs of `tvsjax.kpis` (term: definition; the unit
that counts 1.0; default weight; why):

- `yaw`: RMS(r − r_target) after the event; 0.05 rad/s; 1.0; the handling target.
- `sideslip`: (max(0, β_peak − β_lim)/0.05 rad)², β_lim = 0.10 rad; 1.0; stability.
- `spin`: 1 if the run spun out (`Status.SPUN_OUT`); 5.0; stability (a judge, no gradient).
- `chatter`: torque_chatter; 1000 N·m/s; 0.05; drivetrain wear and noise.
- `energy`: battery energy over the manoeuvre; 10 kJ; 0.1; the TV car must not waste.
- `fallback`: fraction of non-optimal allocation steps; 1.0; yaw/power relaxations.
- `speed`: RMS of max(0, V_target − V) after the event (speed-tracking driver); 1 m/s; 1.0;
  performance at the limit: holding the commanded speed through the turn.
- `lateral_acceleration`: −a_y,peak; 10 m/s²; 0.0; an optional reward.

The weights make 1 unit of each term about equally important at PER22's baseline (yaw error of
0.05 rad/s ≈ a 1 m/s speed loss ≈ 20 kN·m/s of chatter ≈ 100 kJ). The training loss of a
minibatch is the mean + `tune.cvar_weight`·CVaR_α (mean of the worst ⌈α·B⌉ scenario objectives,
α = `tune.cvar_level`) + the optional spline smoothness penalty.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from tvsjax import manoeuvres as _man
from tvsjax import simulate as _sim
from tvsjax._numerics import safe_norm

TERMS = ("yaw", "sideslip", "spin", "chatter", "energy", "fallback", "speed",
         "lateral_acceleration")
"""Objective terms, in the order of the table in the module docstring."""


def yaw_target(res: _sim.SimResult, scenario, w: Mapping[str, float]) -> jax.Array:
    """r_target [rad/s] per controller step of the reference single-track vehicle (above)."""
    tr = res.trace
    v = safe_norm(tr.vx, tr.vy)
    L = scenario.controller.geometry.wheelbase
    r_lin = tr.delta * v / (L + w["target_understeer"] * jnp.square(v))
    mu = jnp.mean(scenario.plant.mu_road * scenario.manoeuvre.mu_road)
    r_cap = mu * w["target_ay"] / jnp.maximum(v, 1.0)
    return jnp.clip(r_lin, -r_cap, r_cap)


def speed_deficit(res: _sim.SimResult, man: _man.Manoeuvre) -> jax.Array:
    """RMS of max(0, target speed − speed) [m/s] after the event, where the driver tracks
    speed (pedal not overridden)."""
    tr = res.trace
    speed = jnp.hypot(tr.vx, tr.vy)
    _, pw = jax.vmap(lambda t: _man.pedal_at(man, t))(tr.t)
    wt = (tr.t >= man.t_event) * (tr.t <= man.duration) * (1.0 - pw)
    deficit = jnp.maximum(tr.target_speed - speed, 0.0)
    return jnp.sqrt(jnp.sum(wt * deficit**2) / jnp.maximum(jnp.sum(wt), 1.0) + 1e-12)


def scenario_objective(res: _sim.SimResult, scenario, w: Mapping[str, float]):
    """(total, terms) of one scenario: the weighted sum and the unweighted terms (dict)."""
    k = res.kpis
    tr = res.trace
    man = scenario.manoeuvre
    after = (tr.t >= man.t_event) & (tr.t <= man.duration)
    err = tr.r - yaw_target(res, scenario, w)
    yaw = jnp.sqrt(jnp.sum(after * err**2) / jnp.maximum(jnp.sum(after), 1.0) + 1e-12)
    spun = ((res.status & int(_sim.Status.SPUN_OUT)) != 0).astype(yaw.dtype)
    terms = {
        "yaw": yaw / 0.05,
        "sideslip": (jnp.maximum(k["beta_peak"] - w["beta_limit"], 0.0) / 0.05) ** 2,
        "spin": spun,
        "chatter": k["torque_chatter"] / 1000.0,
        "energy": k["energy"] / 1e4,
        "fallback": k["fallback_fraction"],
        "speed": speed_deficit(res, man),
        "lateral_acceleration": -k["ay_peak"] / 10.0,
    }
    total = sum(w[name] * v for name, v in terms.items())
    return total, terms


def cvar(values: jax.Array, weights: jax.Array, level: float) -> jax.Array:
    """CVaR_level: mean of the worst ⌈level·n⌉ of the weighted-in `values` (n = their count;
    zero-weight padding never counts). Differentiable (sort)."""
    n = values.shape[0]
    k = max(1, math.ceil(level * n))
    masked = jnp.where(weights > 0, values, -jnp.inf)
    worst = jnp.sort(masked)[::-1][:k]
    ok = jnp.isfinite(worst)
    return jnp.sum(jnp.where(ok, worst, 0.0)) / jnp.maximum(jnp.sum(ok), 1)
