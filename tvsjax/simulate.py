"""Closed-loop simulation: driver -> controller -> (delay) -> plant, batched and differentiable.

One scenario is a `Scenario` pytree (plant, controller, driver, manoeuvre, noise seed). The
loop for ONE scenario is a `lax.scan` over controller periods (15 ms); inside each period the
plant (`dynamics.step`, `PlantParams.n_substeps` implicit substeps) runs with the controller's
torque command held (zero-order hold). With a sensor-to-motor delay `SimConfig.delay` = n·f + δ
(PER's simulations: 22 ms; 0 by default), the command of period k − n − 1 acts for the first δ
of period k and that of period k − n for the rest: two plant calls per period, exact for any
delay, and one call when δ = 0. `simulate_batch` vmaps it over a leading scenario axis and jits
the whole thing, so N scenarios are one compiled call.

Reverse-mode memory: each controller period is wrapped in `jax.checkpoint`, so the backward
pass stores only the loop carry per period (tens of floats per scenario) and recomputes the
period, instead of storing every intermediate of every substep; inside it, `dynamics.step`
rematerialises each plant substep in turn (its module docstring, "Derivatives"). With
`SimConfig.save_substeps` (automatic by default: on wherever a device's batch runs in
chunks, as on CPU devices, `stores_substeps`) the period checkpoint also stores what
`dynamics.step` names `SUBSTEP_CARRY`: each substep's state and loads and the step's result,
~300 floats per scenario and period, so the recomputed period runs the controller but not the
plant, and a gradient evaluates the plant twice instead of three times. Measured
(docs/timings.md, session 15; the tuner's loss value and gradient, 1024 turns × 10 s, 2 CPU
devices, one process each, two pairs): 19.5 → 16.5 s and 22.1 → 19.6 s (4.9× → 4.1× and 5.2×
→ 4.6× the loss alone), peak RSS 1.42–1.45 → 2.16–2.17 GiB with reverse mode through the whole
minibatch. The tuner now differentiates chunk by chunk (`tvsjax.tuning.step`, session 16), so
only one chunk's stored substeps are live at a time: 1.35 → 1.50 GiB there, the gradient 4.4×
the loss alone with the option and 4.9× without (3.8–4.4× and 4.7–5.4× over five runs;
session 18, the two alternated in one process: 20.1 against 23.4 s). So it is on where
batches run in chunks (the tuner's gradient, taken chunk by chunk, then stores ~100 MB per
device at chunks of 128 × 10 s) and off where a device runs its whole slice as one vmap
(GPUs by default), whose stored substeps would grow with the batch (~1.2 kB per scenario and
period). On the default job's small minibatch it makes no difference either way (session 15).
The same policy stores the loss-aware allocator's sign orthant (`allocator.ORTHANT`, 4
booleans per period), so the recomputed period also leaves out the search that chose it
(session 22: the default tuner's gradient at 128 × 1 s in 0.85 of the time); without
`save_substeps` the period checkpoint stores that orthant alone (`SAVE_ORTHANT`; session 23:
the same gradient with `save_substeps` off in 0.89 of the time, bit for bit the same values).

Robustness: a failure in one scenario never spoils the others. If a period produces a non-
finite plant state, that scenario's state is frozen at its last finite value and its status
gets `NUMERICAL`; spin-outs (|β| > `SPIN_BETA` or |r| > `SPIN_YAW`) are flagged, not stopped.
A scenario with a non-finite or impossible parameter (`validity.invalid_code`, checked once
per scenario under jit) gets `INVALID_INPUT` and NaN KPIs; the others are untouched.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from tvsjax import controller as _ctl
from tvsjax import devices as _devices
from tvsjax import driver as _drv
from tvsjax import dynamics as _dyn
from tvsjax import kpis as _kpis
from tvsjax import surface as _surface
from tvsjax import tire as _tire
from tvsjax import validity as _validity
from tvsjax._numerics import all_finite, depends_on, safe_norm
from tvsjax.allocation.slipmin import SlipMinConfig
from tvsjax.allocator import ORTHANT, AllocationProblem, AllocatorConfig, AllocStatus
from tvsjax.controller import Allocation, ControllerParams
from tvsjax.driver import DriverParams
from tvsjax.dynamics import PlantParams
from tvsjax.manoeuvres import Manoeuvre

SPIN_BETA = 0.5
"""Body sideslip [rad] beyond which a run is flagged as spun out."""
SPIN_YAW = 4.0
"""Yaw rate [rad/s] beyond which a run is flagged as spun out."""


class Status(enum.IntFlag):
    """Per-scenario result flags (combined with `|`)."""

    OK = 0
    FALLBACK = 1  # some allocation steps were not optimal (yaw or power relaxed, bounds)
    INFEASIBLE = 2  # some allocation steps failed even after relaxation
    SPUN_OUT = 4  # |β| or |r| beyond the spin thresholds at some time
    NUMERICAL = 8  # a non-finite state appeared; the run was frozen at the last finite one
    INVALID_INPUT = 16  # a parameter is non-finite or impossible (`validity`); KPIs are NaN
    OFF_PATH = 32  # path-following: left the reference path by > kpis.OFF_PATH_TOL
    SPEED_NOT_HELD = 64  # steady window: |V - V_target| above kpis.tracking's tolerance
    WINDUP = 128  # the anti-windup clamp was active on more than WINDUP_FRACTION of the steps


WINDUP_FRACTION = 0.5
"""Fraction of controller steps with w = 0 above which a run is flagged `WINDUP`."""


class Scenario(eqx.Module):
    """Everything that varies between runs of one batch (all array leaves)."""

    plant: PlantParams
    controller: ControllerParams
    driver: DriverParams
    manoeuvre: Manoeuvre
    seed: Array  # uint32 seed for the sensor noise

    @classmethod
    def default(cls, manoeuvre: Manoeuvre, seed: int = 0) -> Scenario:
        """The PER22 car and controller on `manoeuvre`."""
        return cls(
            plant=PlantParams.per22(),
            controller=ControllerParams.per22(),
            driver=DriverParams.default(),
            manoeuvre=manoeuvre,
            seed=jnp.asarray(seed, dtype=jnp.uint32),
        )


SAVE_SUBSTEPS = jax.checkpoint_policies.save_only_these_names(_dyn.SUBSTEP_CARRY, ORTHANT)
"""The period checkpoint's policy with `SimConfig.save_substeps`: reverse mode stores each plant
substep's carry and the step's result (`dynamics.SUBSTEP_CARRY`), so the period's
recomputation skips the plant (module docstring, Reverse-mode memory), and the loss-aware
allocator's sign orthant (`allocator.ORTHANT`, 4 booleans), so it also skips the
non-differentiated search that chose it: the default tuner's loss and gradient at 128 × 1 s
in 0.85 (95 % 0.81–0.90) of the time (docs/timings.md, session 22)."""

SAVE_ORTHANT = jax.checkpoint_policies.save_only_these_names(ORTHANT)
"""The period checkpoint's policy without `SimConfig.save_substeps` (GPUs by default): only the
loss-aware allocator's sign orthant is stored (4 booleans per scenario and period), so the
recomputed period runs the plant again but not the search that chose the orthant. Measured on
CPU (docs/timings.md, session 23; the default tuner's loss and gradient at 128 × 1 s on one
device, `save_substeps` off, against storing nothing): 0.885 (95 % 0.83–0.94) of the time,
the loss and gradient bit for bit the same."""


class SimConfig(eqx.Module):
    """Static settings of a simulation (the same for every scenario of a batch).

    - `duration` [s]: simulated time (scan length); shorter manoeuvres are masked in KPIs.
    - `allocation`: `Allocation.DIFFERENTIABLE` (default), `EXACT` (qpsolvers, validation) or
      `EQUAL` (no torque vectoring baseline).
    - `delay` [s]: sensor-to-motor delay (0 = none; PER's simulations used 0.022).
    - `noise`: standard deviations of additive sensor noise on (speed [m/s], yaw rate [rad/s],
      wheel speed [rad/s], acceleration [m/s²]); all 0 = perfect sensing.
    - `decimate`: keep every k-th controller step in the returned trace.
    - `checkpoint`: rematerialise each period in reverse mode (bounded memory).
    - `save_substeps`: with `checkpoint`, reverse mode also stores each plant substep's state
      and loads (~1.2 kB per scenario and period in float32) so that recomputing a period
      skips the plant: a faster gradient for more memory (module docstring, Reverse-mode
      memory; a job file's `simulation.save_substeps`). None (default) = automatic:
      `stores_substeps`, on wherever the batch runs in chunks (`chunk`). The tuner
      differentiates chunk by chunk, so only one chunk's are stored at a time; `jax.grad`
      through a whole chunked `simulate_batch` stores every chunk's (pass False there to keep
      only the per-period carries). No effect on forward values.
    - `record_allocation`: also return every controller step's allocation problem
      (`SimResult.problems`, for allocator parity checks on closed-loop data).
    - `allocator`: the differentiable allocator's settings (its weights are array leaves).
    - `chunk`: `simulate_batch` (and the tuner's loss) runs a device's slice of the batch
      (`tvsjax.devices`) larger than this as a loop over equal chunks of at most this many
      scenarios inside the one compiled call (`jax.lax.map`; the slice is padded to whole
      chunks, `chunk_size`), which keeps the working set in cache at large batches (a job
      file's `simulation.device_chunk`); 0 = one vmap over the slice; None
      (default) = `CPU_CHUNK` on CPU devices, 0 on GPUs and TPUs (which want the whole batch
      in one vmap). Per-scenario results agree with the unchunked call to float rounding.
    - `slipmin`: settings of slip-minimisation allocation, used where the controller's
      `allocation_mode` is "slipmin" (`controller.slipmin_allocation`; array leaves tunable;
      default `SlipMinConfig.closed_loop()`).
    - `surface_patches`: False when no scenario's road surface uses a patch slot
      (`surface.patches_in_use`): the plant then skips the patches' coverage
      (`dynamics.step(..., patches=False)`): the same forward values bit for bit, gradients
      equal to float rounding (~1e-6 relative) and ~16 % cheaper for the default tuner's
      step (docs/timings.md, session 22), ~6 % for the forward loop (session 33). The tuner
      sets it from its training and held-out sets (`patches_off_if_unused`), as do `tvsjax
      simulate` (`batch.run_job`), the sensitivity study, sweeps (unless a swept name moves a
      patch, `sweep.runner.moves_patches`) and the criteria programme; default True. A
      scenario that does use a patch under False gets `Status.INVALID_INPUT` (NaN KPIs)
      instead of silently losing it.
    """

    duration: float = eqx.field(static=True, default=10.0)
    allocation: Allocation = eqx.field(static=True, default=Allocation.DIFFERENTIABLE)
    delay: float = eqx.field(static=True, default=0.0)
    noise: tuple[float, float, float, float] = eqx.field(static=True, default=(0.0, 0.0, 0.0, 0.0))
    decimate: int = eqx.field(static=True, default=1)
    checkpoint: bool = eqx.field(static=True, default=True)
    save_substeps: bool | None = eqx.field(static=True, default=None)
    record_allocation: bool = eqx.field(static=True, default=False)
    allocator: AllocatorConfig = AllocatorConfig()
    chunk: int | None = eqx.field(static=True, default=None)
    slipmin: SlipMinConfig = SlipMinConfig.closed_loop()
    surface_patches: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not (self.duration > 0 and math.isfinite(self.duration)):
            raise ValueError(f"SimConfig.duration must be > 0 s, got {self.duration}")
        if self.delay < 0:
            raise ValueError(f"SimConfig.delay must be >= 0 s, got {self.delay}")
        if self.decimate < 1:
            raise ValueError(f"SimConfig.decimate must be >= 1, got {self.decimate}")
        if self.chunk is not None and self.chunk < 0:
            raise ValueError(f"SimConfig.chunk must be >= 0 (0 = no chunking, None = automatic), "
                             f"got {self.chunk}")
        if len(self.noise) != 4 or any(s < 0 for s in self.noise):
            raise ValueError(f"SimConfig.noise must be 4 standard deviations >= 0: {self.noise}")


class SimResult(eqx.Module):
    """Result of one scenario (leading batch axis from `simulate_batch`)."""

    trace: _kpis.Trace
    kpis: dict[str, Array]
    status: Array  # int32 `Status` flags
    final_plant: _dyn.PlantState
    problems: AllocationProblem | None = None  # per step, with `SimConfig.record_allocation`


class _Carry(eqx.Module):
    plant: _dyn.PlantState
    ctrl: _ctl.ControllerState
    drv: _drv.DriverState
    cmd_hist: Array  # (n_hist, 4) last torque commands, newest first
    distance: Array
    flags: Array


def _n_steps(config: SimConfig, period: float) -> int:
    return max(1, int(round(config.duration / period)))


def n_periods(config: SimConfig, period: float) -> int:
    """Number of controller periods of `period` [s] that `simulate` runs for `config`."""
    return _n_steps(config, period)


class DelayLine(eqx.Module):
    """Static plan of the sensor-to-motor delay `SimConfig.delay` = n·f + δ (module
    docstring): `n_lag` = n whole periods, `rem` = δ [s], `split` = δ > 0 (two plant calls per
    period), `n_hist` commands kept (newest first)."""

    n_lag: int = eqx.field(static=True)
    rem: float = eqx.field(static=True)
    split: bool = eqx.field(static=True)
    n_hist: int = eqx.field(static=True)

    @classmethod
    def plan(cls, delay: float, period: float) -> DelayLine:
        n_lag = int(math.floor(delay / period + 1e-9))
        rem = delay - n_lag * period
        return cls(n_lag=n_lag, rem=rem, split=rem > 1e-9 * period, n_hist=n_lag + 2)


def measure(ps: _dyn.PlantState, steer_wheel, config: SimConfig, key, k) -> _ctl.Measurement:
    """The controller's measurement of the plant state (stage 2 of a period): perfect, plus
    `SimConfig.noise` (independent normal draws per period from `key` folded with `k`)."""
    meas = _ctl.Measurement(
        vx=ps.vx, vy=ps.vy, r=ps.r, omega=ps.omega, ax=ps.ax, ay=ps.ay, steer_wheel=steer_wheel
    )
    if not any(s > 0 for s in config.noise):
        return meas
    noise_std = jnp.asarray(config.noise, dtype=float)
    z = jax.random.normal(jax.random.fold_in(key, k), (9,), dtype=noise_std.dtype)
    return _ctl.Measurement(
        vx=meas.vx + noise_std[0] * z[0],
        vy=meas.vy + noise_std[0] * z[1],
        r=meas.r + noise_std[1] * z[2],
        omega=meas.omega + noise_std[2] * z[3:7],
        ax=meas.ax + noise_std[3] * z[7],
        ay=meas.ay + noise_std[3] * z[8],
        steer_wheel=meas.steer_wheel,
    )


def actuate(pp: PlantParams, ps: _dyn.PlantState, cmd: _drv.DriverCommand, hist, line, period,
            patches: bool = True):  # fmt: skip
    """The plant over one period with the delayed commands (stage 4): the command of period
    k − n − 1 for the first δ, that of period k − n for the rest (`DelayLine`). `patches`:
    `SimConfig.surface_patches`."""

    def plant(st, torque, dt):
        inp = _dyn.PlantInput(steer=cmd.steer_wheel, torque=torque, brake=cmd.brake_pressure)
        return _dyn.step(pp, st, inp, dt, patches=patches)

    if line.split:
        ps_mid, _ = plant(ps, hist[line.n_lag + 1], line.rem)
        return plant(ps_mid, hist[line.n_lag], period - line.rem)
    return plant(ps, hist[line.n_lag], period)


def keep_finite(new: _dyn.PlantState, old: _dyn.PlantState):
    """(state, ok): `new` if all its leaves are finite, else `old` (stage 5: NaN guard)."""
    ok = all_finite(new)
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old), ok


def status_flags(flags, alloc_status, ps_new: _dyn.PlantState, ok) -> Array:
    """`flags` with this period's `Status` bits added (stage 6)."""
    beta = jnp.arctan2(ps_new.vy, jnp.maximum(jnp.abs(ps_new.vx), 0.5))
    spun = (jnp.abs(beta) > SPIN_BETA) | (jnp.abs(ps_new.r) > SPIN_YAW)
    st = alloc_status
    flags = flags | jnp.where(st != 0, int(Status.FALLBACK), 0)
    flags = flags | jnp.where((st & int(AllocStatus.FAILED)) != 0, int(Status.INFEASIBLE), 0)
    flags = flags | jnp.where(spun, int(Status.SPUN_OUT), 0)
    return flags | jnp.where(ok, 0, int(Status.NUMERICAL))


def record(t, pp: PlantParams, ps_new, pout, cmd, cout, distance) -> _kpis.Trace:
    """One row of the trace (stage 7), at the end of the period t [s]."""
    mu_x = _tire.mux(pp.tire, pout.fz) * pp.mu_road
    mu_y = _tire.muy(pp.tire, pout.fz) * pp.mu_road
    cap_x = jnp.maximum(mu_x * pout.fz, 1.0)
    cap_y = jnp.maximum(mu_y * pout.fz, 1.0)
    util = safe_norm(pout.fx / cap_x, pout.fy / cap_y)
    return _kpis.Trace(
        t=t,
        x=ps_new.x,
        y=ps_new.y,
        psi=ps_new.psi,
        vx=ps_new.vx,
        vy=ps_new.vy,
        r=ps_new.r,
        ax=ps_new.ax,
        ay=ps_new.ay,
        distance=distance,
        steer_wheel=cmd.steer_wheel,
        delta=0.5 * (pout.steer[0] + pout.steer[1]),  # the plant's front wheel angles
        r_ref=cout.r_ref,
        r_des=cout.r_des,
        torque=cout.torque,
        lb=cout.lb,
        ub=cout.ub,
        fz=pout.fz,
        fx=pout.fx,
        fy=pout.fy,
        alpha=pout.alpha,
        slip=pout.slip,
        utilisation=util,
        power=pout.p_batt,
        energy=ps_new.e_batt,
        pedal=cmd.pedal,
        brake_pressure=cmd.brake_pressure,
        target_speed=cmd.target_speed,
        alloc_status=cout.status,
        wound_up=cout.wound_up,
    )


def simulate(scenario: Scenario, config: SimConfig | None = None) -> SimResult:
    """Simulate ONE scenario (pure; vmap or use `simulate_batch` for many).

    One controller period (`period_step`, a `lax.scan` body) runs these stages in order:
    1. driver (`driver.step`): pedal, brake pressure, steering-wheel angle;
    2. `measure`: sensors (+ noise);
    3. controller (`controller.step`): yaw reference, PI, tire estimates, bounds, allocator;
    4. `actuate`: delay line and plant (`dynamics.step`, n_substeps implicit substeps);
    5. `keep_finite`: the NaN guard;
    6. distance and `status_flags`;
    7. `record`: the trace row. KPIs are computed once from the whole trace.
    """
    if config is None:
        config = SimConfig()
    cp = scenario.controller
    man = scenario.manoeuvre
    # the manoeuvre's per-wheel friction multiplies the plant's road friction (split-μ)
    pp = eqx.tree_at(lambda p: p.mu_road, scenario.plant, scenario.plant.mu_road * man.mu_road)
    period = cp.period
    n_steps = _n_steps(config, period)
    line = DelayLine.plan(config.delay, period)
    key = jax.random.key(scenario.seed)

    plant0 = _dyn.PlantState.initial(man.v0, params=pp)
    # INVALID_INPUT enters the loop's flags, so the check is one value the loop carries: read
    # after the loop it is a bit test; used there directly, XLA's CPU fusion duplicated the
    # whole check into every KPI's mask (15 % of the tuner step's instructions, session 20)
    invalid0 = _validity.invalid_code(scenario) != 0
    if not config.surface_patches:  # the plant would ignore a patch in use (SimConfig)
        invalid0 = invalid0 | _surface.patches_in_use(pp.surface)
    carry0 = _Carry(
        plant=plant0,
        ctrl=_ctl.ControllerState.initial(),
        drv=_drv.DriverState.initial(),
        cmd_hist=jnp.zeros((line.n_hist, 4)),
        distance=jnp.zeros(()),
        flags=jnp.where(invalid0, int(Status.INVALID_INPUT), 0).astype(jnp.int32),
    )
    # every float carry dependent on the scenario from the start: `lax.scan`'s fixed points
    # over non-zero tangents and batched carries then end at their first pass (`depends_on`)
    carry0 = depends_on(carry0, scenario)

    def period_step(carry: _Carry, k):
        t = k * period
        ps = carry.plant
        speed = safe_norm(ps.vx, ps.vy)
        drv_state, cmd = _drv.step(
            scenario.driver, carry.drv, man, t, ps.x, ps.y, ps.psi, speed, period
        )
        meas = measure(ps, cmd.steer_wheel, config, key, k)
        ctrl_state, cout = _ctl.step(
            cp,
            carry.ctrl,
            meas,
            cmd.pedal,
            cmd.brake_pressure,
            allocation=config.allocation,
            allocator_config=config.allocator,
            slipmin_config=config.slipmin,
        )
        hist = jnp.concatenate([cout.torque[None], carry.cmd_hist[:-1]], axis=0)
        ps_new, pout = actuate(pp, ps, cmd, hist, line, period, config.surface_patches)
        ps_new, ok = keep_finite(ps_new, ps)
        speed_new = safe_norm(ps_new.vx, ps_new.vy)
        distance = carry.distance + 0.5 * (speed + speed_new) * period
        flags = status_flags(carry.flags, cout.status, ps_new, ok)
        rec = record(t + period, pp, ps_new, pout, cmd, cout, distance)
        new = _Carry(
            plant=ps_new,
            ctrl=ctrl_state,
            drv=drv_state,
            cmd_hist=hist,
            distance=distance,
            flags=flags,
        )
        return new, (rec, cout.problem if config.record_allocation else None)

    policy = SAVE_SUBSTEPS if stores_substeps(config) else SAVE_ORTHANT
    body = jax.checkpoint(period_step, policy=policy) if config.checkpoint else period_step
    final, (trace, problems) = jax.lax.scan(body, carry0, jnp.arange(n_steps))
    window = jnp.minimum(man.duration, n_steps * period)
    kp = _kpis.compute(trace, window, man.t_event, cp.geometry.wheelbase)
    status, track = window_status(final.flags, trace, man, window)
    kp = {**kp, **{k: track[k] for k in _kpis.TRACKING_NAMES}}
    invalid = (final.flags & int(Status.INVALID_INPUT)) != 0  # set before the loop
    kp = {k: jnp.where(invalid, jnp.nan, v) for k, v in kp.items()}
    status = status | jnp.where(kp["windup_fraction"] > WINDUP_FRACTION, int(Status.WINDUP),
                                0).astype(status.dtype)  # fmt: skip
    trace = decimate(trace, config.decimate)
    return SimResult(
        trace=trace, kpis=kp, status=status, final_plant=final.plant, problems=problems
    )


def window_status(flags: Array, trace: _kpis.Trace, man: Manoeuvre, duration: Array):
    """Final `Status` of one run from the loop's flags and its full-rate trace: FALLBACK and
    INFEASIBLE from the allocation steps INSIDE the manoeuvre (t <= duration, the window of
    `fallback_fraction`, so FALLBACK is set exactly when that fraction is > 0), plus
    OFF_PATH (`path_error` > `kpis.OFF_PATH_TOL`) and SPEED_NOT_HELD (`speed_error` >
    `speed_tolerance`) from `kpis.tracking`. Returns (status, tracking KPIs)."""
    in_run = trace.t <= duration + 1e-9
    st = jnp.where(in_run, trace.alloc_status, 0)
    flags = flags & ~jnp.int32(int(Status.FALLBACK) | int(Status.INFEASIBLE))
    flags = flags | jnp.where(jnp.any(st != 0), int(Status.FALLBACK), 0)
    failed = jnp.any((st & int(AllocStatus.FAILED)) != 0)
    flags = flags | jnp.where(failed, int(Status.INFEASIBLE), 0)
    track = _kpis.tracking(trace, man, duration)
    flags = flags | jnp.where(track["path_error"] > _kpis.OFF_PATH_TOL, int(Status.OFF_PATH), 0)
    slow = track["speed_error"] > track["speed_tolerance"]
    flags = flags | jnp.where(slow, int(Status.SPEED_NOT_HELD), 0)
    return flags.astype(jnp.int32), track


CPU_CHUNK = 128
"""`SimConfig.chunk` = None on CPU devices: scenarios per chunk of a device's slice. Measured
on the 2-core development VM (docs/timings.md, session 10; closed loop, 2 s, 2 CPU devices,
alternated in one process): batch 4096 81 k car-steps/s unchunked, 86 k / 124 k / 108 k with
chunks of 256 / 128 / 64; batch 1024 94 k unchunked, 130 k with chunks of 128."""


def _chunk_limit(config: SimConfig) -> int:
    """The configured chunk size (`SimConfig.chunk`; None: `CPU_CHUNK` on CPU devices, 0
    otherwise; the exact allocator's path only when given)."""
    limit = config.chunk
    if limit is None:
        cpu = jax.local_devices()[0].platform == "cpu"
        limit = CPU_CHUNK if cpu and config.allocation != Allocation.EXACT else 0
    return limit


def stores_substeps(config: SimConfig) -> bool:
    """Whether reverse mode stores the plant's substeps (`SimConfig.save_substeps`; module
    docstring, Reverse-mode memory): the setting when given, else (None, automatic) True
    wherever batches run in chunks (`chunk_size`'s limit > 0: CPU devices by default), whose
    size bounds the stored memory where the gradient is taken chunk by chunk (the tuner), and
    False where a device runs its slice as one vmap."""
    if config.save_substeps is not None:
        return config.save_substeps
    return _chunk_limit(config) > 0


def chunk_size(n: int, config: SimConfig, shards: int = 1) -> int:
    """Scenarios per chunk (0: no chunking) for a batch of `n` split over `shards` devices: the
    slice of ceil(n/shards) is cut into the fewest equal chunks of at most the configured
    size (`SimConfig.chunk`; None: `CPU_CHUNK` on CPU devices, 0 otherwise), so padding the
    batch to a multiple of shards × chunk adds at most one scenario per chunk. The exact
    allocator's path (host callbacks) is chunked only when `chunk` is given."""
    limit = _chunk_limit(config)
    per = -(-n // max(shards, 1))
    if not 0 < limit < per:
        return 0
    k = -(-per // limit)
    return -(-per // k)


def patches_off_if_unused(config: SimConfig, *batches: Scenario) -> SimConfig:
    """`config` with `surface_patches` False when no scenario of the concrete `batches` (each
    stacked or single) uses a road patch slot (`surface.patches_in_use`), else `config` as it
    is. One decision for all the batches, so a job that runs them through one compiled
    program (the tuner's training and held-out sets) keeps one program."""
    used = any(bool(np.asarray(_surface.patches_in_use(b.plant.surface))) for b in batches)
    return config if used else dataclasses.replace(config, surface_patches=False)


def batch_devices(n: int, config: SimConfig, devices: int | None = None) -> int:
    """How many local devices `simulate_batch` splits a batch of `n` scenarios over: one with
    the exact allocator (its host callbacks), else `devices.n_shards` (the fewest devices that
    give each the shortest slice), at most `devices` (None = no limit). For callers that
    report per-device rates (the benchmarks)."""
    shards = 1 if config.allocation == Allocation.EXACT else _devices.n_shards(n, exact=False)
    if devices is not None:
        shards = max(1, min(shards, int(devices)))
    return shards


def simulate_batch(
    scenarios: Scenario, config: SimConfig | None = None, devices: int | None = None
) -> SimResult:
    """Simulate a batch of scenarios (leading axis on every leaf) in one compiled call.

    With several local devices (`tvsjax.devices`: GPUs, or the CPU devices the `tvsjax`
    command makes, one per core) the batch is split over them (at most `devices` of them;
    None = all, 1 = one device), padded to a multiple of their number by repeating the last
    scenario (the copies are dropped); the exact allocator's host callbacks run on one device.
    On each device a slice larger than the chunk size runs as a loop over equal chunks
    (`SimConfig.chunk`, `chunk_size`; by default on CPU devices), the batch padded the same
    way to whole chunks."""
    if config is None:
        config = SimConfig()
    n = _devices.batch_size(scenarios)
    shards = batch_devices(n, config, devices)
    chunk = chunk_size(n, config, shards)
    padded, n = _devices.pad_batch(scenarios, shards * max(chunk, 1))
    return _devices.unpad(_simulate_batch(padded, config, shards, chunk), n)


@eqx.filter_jit
def _simulate_batch(
    scenarios: Scenario, config: SimConfig, shards: int, chunk: int
) -> SimResult:
    return _devices.vmap_sharded(lambda s: simulate(s, config), scenarios, shards, chunk)


def decimate(trace: _kpis.Trace, k: int) -> _kpis.Trace:
    """Every k-th controller step of ONE scenario's trace (time axis first; the last step of
    each group of k). KPIs are always computed from the full-rate trace before decimation."""
    if k == 1:
        return trace
    return jax.tree.map(lambda a: a[k - 1 :: k], trace)


def stack_scenarios(scenarios) -> Scenario:
    """Stack a list of `Scenario`s along a new leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
