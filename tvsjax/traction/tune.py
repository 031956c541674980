r"""Tuning hook for the traction controller: the SRC gains on a low-μ launch (issue 15, item 5).

The slip-ratio PI of seed 002 §2.2.2 (`controllers.SRCParams`: k_p, k_i, target λ*) tuned by
optax through the closed loop of `traction.loop` (driver → PER's controller → SRC cap →
PER's LP → plant), the way `tvsjax.tune` tunes the TV controller: gradient descent on a
training set, then a **validation** on held-out road friction with the non-smooth controller
(PER's LP solved exactly on the host, `run_loop(..., exact=True)`, fresh runs), and the
result accepted only if it beats the baseline there.

**Objective**: $J = -\frac{1}{N}\sum_k d_k$, the mean distance [m] covered in `duration` s at
full pedal from `v0`, on roads with friction factors `mu` (one run each, batched).
Parameters are log-scaled, θ = (ln k_p, ln k_i[, ln λ*]), so Adam's steps are relative.

**Why a rolling launch** (measured, float64, `experiments/seed002_traction_compare.py
--grad-check`, 0.45 s at μ × 0.5, per unit ln gain). From rest (v0 = 0) the cost is rough:
J spreads over 0.195 m within ±1e-4 in ln k_p (21 points), and central differences move from
(0.88, 1.29) at h = 0.1 through (−130, 368) at h = 1e-4 and (−15609, −1204) at h = 1e-6 to
(−7595.50, −1208.64) at h = 1e-8. AD of the unbatched loop gives (−7595.60, −1208.64), the
derivative at that point, so there is no wrong derivative (no stop_gradient or missing
double-where in the path); but the same point run through `vmap` (equal up to rounding)
gives AD (−6703.9, −1070.3): the launch trajectory sits on switches whose side is decided
by rounding. They are in the spin-up (observed: the wheels spin at plant slip 3.5 below the
plant's slip regularisation speed of 0.5 m/s and SRC's cap sits on its clip at 0 for six
periods; candidates not isolated one by one: those clips, the exact left/right tie in the
speed estimator's min on a symmetric launch, the motors crossing PER's regen threshold
ω_regen_min). The earlier "AD −6.9e3 vs FD −2.19" (float32, h = 0.02) was this: a
secant over a rough function, not a bug. From 3 m/s (motor speed above ω_regen_min, wheel
speed above 0.5 m/s, no clip at 0) J is smooth (spread 1.75e-6 m over ±1e-4, the linear
part alone) and AD (−0.00872702480, −0.01708861088) matches FD at h = 1e-4
(−0.00872702490, −0.01708861088) to 1e-8 relative (and at every h from 1e-2 to 1e-6 to
2e-4 relative or better), so the hook tunes rolling launches (`tests/test_traction_tune.py`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tvsjax._errors import UserError
from tvsjax.traction.controllers import TractionMode
from tvsjax.traction.loop import LoopScenario, run_loop, variant

__all__ = ["SRCLaunch", "SRCTuneResult", "launch_batch", "objective", "src_theta",
           "tune_src", "with_src_theta"]


@dataclasses.dataclass(frozen=True)
class SRCLaunch:
    """The launch objective's settings (static).

    v0 [m/s] initial speed (≥ 3: see the module docstring), duration [s], mu the training
    road-friction factors (each in (0, 2], one run each), tune_target: also tune λ*.
    """

    v0: float = 3.0
    duration: float = 0.6
    mu: tuple[float, ...] = (0.5,)
    tune_target: bool = False

    def __post_init__(self):
        if not (0.0 <= self.v0 <= 40.0):
            raise UserError(f"SRCLaunch.v0 must be in [0, 40] m/s, got {self.v0}")
        if not self.duration > 0:
            raise UserError(f"SRCLaunch.duration must be > 0 s, got {self.duration}")
        if not self.mu or any(not (0.0 < m <= 2.0) for m in self.mu):
            raise UserError(f"SRCLaunch.mu must be friction factors in (0, 2], got {self.mu}")


def launch_batch(launch: SRCLaunch, mu: Sequence[float] | None = None) -> LoopScenario:
    """Stacked `LoopScenario`s: full-pedal straight launches, SRC with PER's yaw controller,
    one per friction factor (`mu`, default `launch.mu`)."""
    from tvsjax import manoeuvres as M

    mus = launch.mu if mu is None else tuple(mu)
    scs = []
    for m in mus:
        man = M.make(duration=launch.duration, v0=launch.v0, pedal=((0.0,), (1.0,), (1.0,)),
                     mu_road=m)
        scs.append(LoopScenario.default(man, variant(TractionMode.SRC, False, True)))
    return jax.tree.map(lambda *x: jnp.stack(x), *scs)


def src_theta(batch: LoopScenario, tune_target: bool = False) -> jax.Array:
    """θ = (ln k_p, ln k_i[, ln λ*]) of the first scenario of `batch`."""
    src = batch.traction.src
    vals = [src.k_p, src.k_i] + ([src.target] if tune_target else [])
    return jnp.log(jnp.stack([jnp.ravel(jnp.asarray(v))[0] for v in vals]))


def with_src_theta(batch: LoopScenario, theta: jax.Array) -> LoopScenario:
    """`batch` with every scenario's SRC gains (and λ* if θ has 3 entries) set from θ."""
    n = jax.tree.leaves(batch)[0].shape[0]
    g = jnp.exp(theta)
    full = lambda v: jnp.full((n,), v)
    out = eqx.tree_at(lambda s: (s.traction.src.k_p, s.traction.src.k_i), batch,
                      (full(g[0]), full(g[1])))
    if theta.shape[0] == 3:
        out = eqx.tree_at(lambda s: s.traction.src.target, out, full(g[2]))
    return out


def objective(theta: jax.Array, batch: LoopScenario, duration: float,
              exact: bool = False) -> jax.Array:
    """J(θ) = −mean distance [m] after `duration` s (module docstring). Pure; differentiable
    unless `exact` (PER's LP through the host solver)."""
    b = with_src_theta(batch, theta)
    tr = jax.vmap(lambda s: run_loop(s, duration, include_slipmin=False, exact=exact))(b)
    return -jnp.mean(tr.distance[:, -1])


class SRCTuneResult(eqx.Module):
    """Outcome of `tune_src` (plain Python numbers).

    gains0, gains: {k_p, k_i[, target]} before/after; history: [(step, J_train, k_p, k_i)];
    train_before/after: J on the training set (differentiable allocator);
    heldout_before/after: J on the held-out friction in fresh runs with PER's LP solved
    exactly (the validation); improved: heldout_after < heldout_before.
    """

    gains0: dict
    gains: dict
    history: list
    train_before: float
    train_after: float
    heldout_before: float
    heldout_after: float
    improved: bool


def _gains(theta) -> dict:
    g = np.exp(np.asarray(theta, dtype=np.float64))
    out = {"k_p": float(g[0]), "k_i": float(g[1])}
    if g.shape[0] == 3:
        out["target"] = float(g[2])
    return out


def tune_src(launch: SRCLaunch = SRCLaunch(), heldout_mu: Sequence[float] = (0.4,),
             steps: int = 6, lr: float = 0.3) -> SRCTuneResult:
    """Adam (optax) on θ for `steps` steps on the training launches, keep the best training
    iterate, then validate it on `heldout_mu` with the exact allocator (module docstring)."""
    import optax

    if steps < 1:
        raise UserError(f"tune_src: steps must be >= 1, got {steps}")
    if not heldout_mu or any(not (0.0 < m <= 2.0) for m in heldout_mu):
        raise UserError(f"tune_src: heldout_mu must be friction factors in (0, 2], got "
                        f"{tuple(heldout_mu)}")
    train = launch_batch(launch)
    theta0 = src_theta(train, launch.tune_target)
    vg = jax.jit(jax.value_and_grad(lambda th: objective(th, train, launch.duration)))
    opt = optax.adam(lr)
    state = opt.init(theta0)
    theta = theta0
    history = []
    best = (np.inf, theta0)
    j0 = None
    for k in range(steps + 1):
        j, g = vg(theta)
        j = float(j)
        if j0 is None:
            j0 = j
        history.append((k, j, *_gains(theta).values()))
        if np.isfinite(j) and j < best[0]:
            best = (j, theta)
        if k == steps:
            break
        upd, state = opt.update(g, state)
        theta = optax.apply_updates(theta, upd)
    held = launch_batch(launch, heldout_mu)
    val = jax.jit(lambda th: objective(th, held, launch.duration, exact=True))
    h0, h1 = float(val(theta0)), float(val(best[1]))
    return SRCTuneResult(gains0=_gains(theta0), gains=_gains(best[1]), history=history,
                         train_before=j0, train_after=best[0], heldout_before=h0,
                         heldout_after=h1, improved=bool(h1 < h0))
