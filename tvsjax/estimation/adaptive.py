r"""Torque vectoring that adapts to the estimated road friction (seed 003 + TVS_SPEC 6–7).

Every controller period the friction estimate (`friction.step` on the car's a_y, r, v_x,
front road-wheel angle and the yaw moment of the commanded drive forces, which the estimator
must subtract on a torque-vectoring car) gives a friction scale $s_\mu$ relative to dry road
(`mu_est`: the class value with hysteresis, the prior 1 until the estimate is valid). Before
the controller step, `adapt_controller` scales three of the controller's beliefs by it:

- the controller tire's friction factors λ_μx, λ_μy (`TireParams.lambda_mux/lambda_muy`): the
  F_y estimate saturates at the road's grip and the slip limit T_SL = F_xmax/C_T2F
  (TVS_SPEC 7) falls with μ, so the allocator stops asking a slippery road for dry-road torque;
- the friction-limited yaw ceiling r_max(V) (`yaw_rmax`, TVS_SPEC 6): r_max is a lateral-
  acceleration budget per speed, c·μ(V)·g/V, so it scales with μ.

**Where the hook lives, and why.** `tvsjax.simulate` (owned elsewhere) has no per-period
parameter hook, and adding one would touch its inner loop. `simulate` here is a separate
closed loop built only from public stage functions (`driver.step`, `controller.step`,
`dynamics.step`, `friction.step`) with the same order as `tvsjax.simulate.simulate`
(driver → measurement → controller → plant, zero-order hold, perfect sensing, no delay). It is
a `lax.scan` over controller periods, pure and vmappable (also over the adaptation mode);
mode "none" is the fixed-μ controller with the estimator only watching. If the controller
gains a μ(V) leaf for the c·μ(V)·g/V ceiling, `adapt_controller` should scale that leaf
instead of `yaw_rmax`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from tvsjax import controller as _ctl
from tvsjax import driver as _drv
from tvsjax import dynamics as _dyn
from tvsjax import steering as _steering
from tvsjax._numerics import depends_on, safe_norm
from tvsjax.estimation import friction as _fr
from tvsjax.simulate import SPIN_BETA, SPIN_YAW, Scenario, keep_finite


def adapt_controller(cp: _ctl.ControllerParams, mu_scale: Array) -> _ctl.ControllerParams:
    """`cp` with its tire friction factors and yaw ceiling multiplied by `mu_scale` [-]."""
    return eqx.tree_at(
        lambda c: (c.tire.lambda_mux, c.tire.lambda_muy, c.yaw_rmax),
        cp,
        (cp.tire.lambda_mux * mu_scale, cp.tire.lambda_muy * mu_scale, cp.yaw_rmax * mu_scale),
    )


class _Carry(eqx.Module):
    plant: _dyn.PlantState
    ctrl: _ctl.ControllerState
    drv: _drv.DriverState
    est: _fr.EstimatorState
    mu: Array


MODES = {"none": 0, "class": 1, "continuous": 2}
"""Adaptation modes (`simulate`'s `mode`, an int32 array leaf so one compiled loop runs all)."""


def simulate(
    scenario: Scenario,
    est_params: _fr.FrictionEstimatorParams,
    n_steps: int,
    mode: int | Array = 1,
    fixed_scale: float | Array = 1.0,
    *,
    allocation: _ctl.Allocation = _ctl.Allocation.DIFFERENTIABLE,
) -> dict[str, Array]:
    """Closed loop of ONE scenario for `n_steps` (static) controller periods with the friction
    estimator in the loop; the friction scale the controller uses (`adapt_controller`) per
    `mode` (`MODES`):

    - 1 `"class"`: the estimate's class friction (`mu_est`, with hysteresis; prior until valid);
    - 2 `"continuous"`: the continuous scale `mu_scale` of the C₀ estimate once valid;
    - 0 `"none"`: the fixed scale `fixed_scale` (1 = PER22's dry-road controller, numerically
      identical to the unadapted one); the estimator only watches.

    The plant's road friction is `scenario.plant.mu_road` × the manoeuvre's per-wheel factor
    (as in `tvsjax.simulate`) × its `surface`. Returns per-period arrays (leading axis
    `n_steps`): t, x, y, psi, vx, vy, r, ay, beta [rad] (body sideslip atan2(v_y, |v_x|)),
    r_ref, r_des, steer_wheel, pedal, torque (4,), mu_used (the scale the controller used
    this period), finite (the plant state stayed finite; otherwise it is frozen, as in
    `tvsjax.simulate`), and the estimator's c0, mu_est, class_index, status, gate as `est_*`.
    """
    cp0 = scenario.controller
    man = scenario.manoeuvre
    pp = eqx.tree_at(lambda p: p.mu_road, scenario.plant, scenario.plant.mu_road * man.mu_road)
    period = cp0.period
    carry0 = _Carry(
        plant=_dyn.PlantState.initial(man.v0, params=pp),
        ctrl=_ctl.ControllerState.initial(),
        drv=_drv.DriverState.initial(),
        est=_fr.init(est_params),
        mu=jnp.where(mode == 0, fixed_scale, est_params.mu_prior).astype(float),
    )
    # scan's fixed points end at their first pass (`_numerics.depends_on`)
    carry0 = depends_on(carry0, (scenario, est_params, mode, fixed_scale))

    def body(c: _Carry, k):
        t = k * period
        ps = c.plant
        speed = safe_norm(ps.vx, ps.vy)
        ds, cmd = _drv.step(scenario.driver, c.drv, man, t, ps.x, ps.y, ps.psi, speed, period)
        meas = _ctl.Measurement(vx=ps.vx, vy=ps.vy, r=ps.r, omega=ps.omega, ax=ps.ax, ay=ps.ay,
                                steer_wheel=cmd.steer_wheel)  # fmt: skip
        cp = adapt_controller(cp0, c.mu)
        cs, cout = _ctl.step(cp, c.ctrl, meas, cmd.pedal, cmd.brake_pressure,
                             allocation=allocation)  # fmt: skip
        inp = _dyn.PlantInput(steer=cmd.steer_wheel, torque=cout.torque, brake=cmd.brake_pressure)
        ps_new, pout = _dyn.step(pp, ps, inp, period)
        ps_new, ok = keep_finite(ps_new, ps)  # simulate's NaN guard (stage 5)
        delta = 0.5 * (pout.steer[0] + pout.steer[1])
        # yaw moment of the commanded drive forces per unit mass (the controller's own model,
        # TVS_SPEC 7): the estimator must not read it as a lateral-force difference
        theta_l, theta_r = _steering.tire_angles(cp0.steering, cmd.steer_wheel)
        arm_x, _ = _ctl.moment_arms(cp0, theta_l, theta_r)
        mz = jnp.sum(arm_x * cp0.c_t2f * cout.torque) / cp0.mass
        es, eo = _fr.step(est_params, c.est, ps_new.ay, ps_new.r, ps_new.vx, delta, period, mz)
        beta = jnp.arctan2(ps_new.vy, jnp.maximum(jnp.abs(ps_new.vx), 0.5))
        rec = dict(
            t=t + period, x=ps_new.x, y=ps_new.y, psi=ps_new.psi, vx=ps_new.vx, vy=ps_new.vy,
            r=ps_new.r, ay=ps_new.ay, beta=beta, r_ref=cout.r_ref, r_des=cout.r_des,
            steer_wheel=cmd.steer_wheel, pedal=cmd.pedal, torque=cout.torque, mu_used=c.mu,
            finite=ok,
            **{f"est_{n}": getattr(eo, n) for n in ("c0", "mu_est", "class_index", "status",
                                                     "gate")},
        )  # fmt: skip
        valid = (eo.status & int(_fr.Status.NOT_EXCITED)) == 0
        mu_cont = jnp.where(valid, eo.mu_scale, est_params.mu_prior)
        mu_next = jnp.where(mode == 0, c.mu, jnp.where(mode == 1, eo.mu_est, mu_cont))
        new = _Carry(plant=ps_new, ctrl=cs, drv=ds, est=es, mu=mu_next)
        return new, rec

    _, rec = jax.lax.scan(jax.checkpoint(body), carry0, jnp.arange(n_steps))
    return rec


def kpis(rec: dict, *, x_finish: float) -> dict[str, Array]:
    """Course KPIs of one run (host or traced arrays): peak |β| [rad], spun (|β| > SPIN_BETA or
    |r| > SPIN_YAW at some time, as `tvsjax.simulate`), yaw tracking RMS |r − r_ref| [rad/s],
    and the time [s] at which the CoG first passes ground X = `x_finish` (inf if never)."""
    beta_pk = jnp.max(jnp.abs(rec["beta"]))
    spun = jnp.any((jnp.abs(rec["beta"]) > SPIN_BETA) | (jnp.abs(rec["r"]) > SPIN_YAW))
    rms = jnp.sqrt(jnp.mean(jnp.square(rec["r"] - rec["r_ref"])))
    passed = rec["x"] >= x_finish
    t_fin = jnp.where(jnp.any(passed), rec["t"][jnp.argmax(passed)], jnp.inf)
    return dict(beta_peak=beta_pk, spun=spun, yaw_rms=rms, time=t_fin)
