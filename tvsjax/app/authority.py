r"""Control authority of torque vectoring: the yaw moment the allocator can add, over (a_y, V).

For each point of a grid of lateral acceleration $a_y$ [m/s²] and speed $V$ [m/s] the car is
put in the controller's own steady state (zero sideslip, $r = a_y/V$, free-rolling wheels, the
front tire angle of its yaw reference inverted, $\theta = (L + K_uV^2)\,r/V$, TVS_SPEC 6, and
the steering-wheel angle that gives it through PER's steering model, TVS_SPEC 2). The
controller's load estimate and tire model (TVS_SPEC 4) give the lateral forces and the slip
limits, `controller.torque_bounds` the per-motor bounds (steady state: no motor-response
limit, $\tau = 0$), `allocator.build_problem` the allocation problem at pedal $d$ (TVS_SPEC 7),
and `allocator.yaw_range` the exact range $[a_{min}, a_{max}]$ of yaw accelerations reachable
under the bounds and the power limit. The yaw moment from the torque distribution alone is

$$\Delta M_z = J_z\,(a - \textstyle\sum_i y_iF_{y,i}/J_z) \quad [\mathrm{N\,m}],$$

positive to the right (SAE, TVS_SPEC 0), so for a right turn ($a_y > 0$) `mz_max` turns the
car further into the turn and `-mz_min` is the stabilising moment. Everything is the
controller's model, not the plant's: the diagram shows what the controller believes it can do.

One point is a pure function of one vehicle; the grid is one `jax.vmap`, jitted once per grid
shape (`authority_map`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import allocator as _alloc
from tvsjax import controller as _ctl
from tvsjax import steering as _steering
from tvsjax import tire as _tire
from tvsjax.controller import ControllerParams
from tvsjax.kinematics import wheel_slip

_SW_TABLE = np.deg2rad(np.linspace(-240.0, 240.0, 961))
"""Steering-wheel angles [rad] of the table that inverts the steering model."""


@dataclasses.dataclass(frozen=True)
class AuthorityMap:
    """`authority_map`'s result (NumPy, shapes (n_v, n_ay) unless noted).

    `speed` (n_v,) [m/s], `ay` (n_ay,) [m/s²], `pedal` [-]; `mz_min`, `mz_max` [N·m] the
    range of the torque-distribution yaw moment; `steer_wheel` [rad] the steady-state
    steering-wheel angle; `valid`: every wheel loaded (estimated F_z > 0) and the steering
    inside the table's ±240°.
    """

    speed: np.ndarray
    ay: np.ndarray
    pedal: float
    mz_min: np.ndarray
    mz_max: np.ndarray
    steer_wheel: np.ndarray
    valid: np.ndarray


def _point(cp: ControllerParams, speed, ay, pedal, sw_table, theta_table):
    """(mz_min, mz_max, steer_wheel, valid) at one (V, a_y) for ONE vehicle."""
    v = jnp.maximum(speed, 0.5)
    r = ay / v
    theta = (cp.geometry.wheelbase + cp.ku * v * v) * r / v
    sw = jnp.interp(theta, theta_table, sw_table)
    inside = (theta >= theta_table[0]) & (theta <= theta_table[-1])
    th_l, th_r = _steering.tire_angles(cp.steering, sw)
    z = jnp.zeros_like(th_l)
    steer4 = jnp.stack([th_l, th_r, z, z])
    vy = jnp.zeros_like(v)
    free = wheel_slip(cp.geometry, v, vy, r, steer4, jnp.zeros(4), cp.r_eff)
    omega = free.v_long / cp.r_eff  # free rolling: slip ratio 0
    sl = wheel_slip(cp.geometry, v, vy, r, steer4, omega, cp.r_eff)
    fz = _ctl.estimated_loads(cp, v, 0.0, ay)
    _, fy = _tire.tire_forces(cp.tire, fz, sl.alpha, sl.slip)
    fy = cp.mu_factor_y * fy
    fxm = cp.mu_factor_x * _tire.fx_max(cp.tire, fz, sl.alpha, cp.k_limit)
    omega_m = cp.gear * omega
    steady = eqx.tree_at(lambda c: c.tau_motor, cp, jnp.zeros_like(cp.tau_motor))
    lb, ub = _ctl.torque_bounds(steady, fxm, omega_m, jnp.zeros(4), jnp.zeros(4))
    arm_x, arm_y = _ctl.moment_arms(cp, th_l, th_r)
    prob = _alloc.build_problem(
        lb=lb, ub=ub, omega_m=omega_m, c_t2f=cp.c_t2f, arm_x=arm_x, arm_y=arm_y, fy=fy,
        J=cp.izz, u=0.0, d=pedal, p_batt=cp.p_batt, p_regen=cp.p_regen, eta_m=cp.eta_m,
        t_prev=jnp.zeros(4), omega_regen_min=cp.omega_regen_min,
    )  # fmt: skip
    a = _alloc.yaw_range(prob)
    mz = cp.izz * (a - prob.yaw_offset)
    valid = jnp.all(fz > 0) & inside
    return mz[0], mz[1], sw, valid


@eqx.filter_jit
def _grid(cp, speeds, ays, pedal, sw_table, theta_table):
    f = lambda v, a: _point(cp, v, a, pedal, sw_table, theta_table)
    return jax.vmap(lambda v: jax.vmap(lambda a: f(v, a))(ays))(speeds)


def authority_map(
    cp: ControllerParams | None = None,
    speeds=None,
    ays=None,
    pedal: float = 0.0,
) -> AuthorityMap:
    """The torque-vectoring yaw-moment range over the grid `speeds` [m/s] × `ays` [m/s²] (a
    right turn for a_y > 0; default 5–25 m/s by 1, 0–15 m/s² by 0.5) at pedal `pedal` ∈
    [−1, 1] (0: coasting, the power interval [−P_regen, 0]); `cp` defaults to PER22's
    controller. See the module docstring."""
    if cp is None:
        cp = ControllerParams.per22()
    if not -1.0 <= float(pedal) <= 1.0:
        from tvsjax._errors import UserError

        raise UserError(f"authority pedal must lie in [-1, 1], got {pedal}")
    speeds = np.linspace(5.0, 25.0, 21) if speeds is None else np.asarray(speeds, dtype=float)
    ays = np.linspace(0.0, 15.0, 31) if ays is None else np.asarray(ays, dtype=float)
    th_l, th_r = _steering.tire_angles(cp.steering, jnp.asarray(_SW_TABLE))
    theta_table = 0.5 * (th_l + th_r)
    out = _grid(cp, jnp.asarray(speeds), jnp.asarray(ays), jnp.asarray(float(pedal)),
                jnp.asarray(_SW_TABLE), theta_table)  # fmt: skip
    mz_min, mz_max, sw, valid = (np.asarray(x) for x in out)
    return AuthorityMap(speeds, ays, float(pedal), mz_min, mz_max, sw, valid.astype(bool))


def authority_figure(m: AuthorityMap):
    """Two panels over (V, a_y): the largest yaw moment into the turn (`mz_max`) and the
    largest stabilising one (`−mz_min`) [N·m]; hatched where the point is not valid."""
    from tvsjax.app.figures import new_figure

    fig, axes = new_figure((11, 4.6), 1, 2, sharey=True)
    data = [(m.mz_max, "into the turn: max ΔM_z"), (-m.mz_min, "stabilising: max −ΔM_z")]
    vmax = max(float(np.nanmax(np.where(m.valid, d, np.nan))) for d, _ in data) or 1.0
    for ax, (d, title) in zip(axes, data, strict=True):
        z = np.where(m.valid, d, np.nan)
        cs = ax.contourf(m.speed, m.ay, z.T, levels=np.linspace(0, vmax, 13), cmap="viridis",
                         extend="both")  # fmt: skip
        ax.contour(m.speed, m.ay, z.T, levels=cs.levels[::2], colors="w", linewidths=0.5)
        bad = ~m.valid.T
        if bad.any():
            ax.contourf(m.speed, m.ay, bad.astype(float), levels=[0.5, 1.5], colors="none",
                        hatches=["//"])  # fmt: skip
        ax.set_title(title + " [N·m]", fontsize=10)
        ax.set_xlabel("speed V [m/s]")
        fig.colorbar(cs, ax=ax, label="N·m")
    axes[0].set_ylabel("lateral acceleration a_y [m/s²] (right turn)")
    fig.suptitle(
        f"Torque-vectoring yaw-moment authority (controller's model, pedal {m.pedal:g}, "
        "zero sideslip; hatched: a wheel unloaded or steering beyond ±240°)",
        fontsize=10,
    )
    return fig
