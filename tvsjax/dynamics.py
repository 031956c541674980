r"""The plant: a planar PER22 vehicle with four spinning wheels, motors, gearboxes and brakes.

This is the *car*, not the controller's model of it (TVS_SPEC 1: keep them apart). Everything
here is for ONE vehicle; batch with `jax.vmap` outside and march in time with `lax.scan`
(`simulate_open_loop`, or the lead's closed loop calling `step` every controller period).

## Frames and signs (TVS_SPEC 0)

- Ground frame: X forward at the start, Y to the right, heading ψ > 0 clockwise seen from
  above (a right turn), $\dot X = v_x\cos\psi - v_y\sin\psi$, $\dot Y = v_x\sin\psi +
  v_y\cos\psi$, $\dot\psi = r$.
- Body (SAE) axes at the CoG: x forward, y right, z down; yaw rate r > 0 is a right turn.
- Wheel order FL, FR, RL, RR; contact points $(l_f, -s_f), (l_f, s_f), (-l_r, -s_r),
  (-l_r, s_r)$ (`kinematics.Geometry.positions`). Wheel spin ω > 0 rolls forward.
- Tire forces $(F_x, F_y)$ in wheel axes (`tire.tire_forces`; α > 0 gives $F_y$ > 0), rotated
  into body axes by the steer angle θ (> 0 steers right):
  $F_{x,b} = F_x\cos\theta - F_y\sin\theta$, $F_{y,b} = F_x\sin\theta + F_y\cos\theta$.

## Equations

Body, 3 DOF (Newton–Euler in body axes, with the Coriolis terms):

$$m(\dot v_x - r v_y) = \textstyle\sum F_{x,b} - D,\qquad m(\dot v_y + r v_x) = \sum F_{y,b},
\qquad I_z\dot r = \sum (x_iF_{y,b,i} - y_iF_{x,b,i}),$$

with aero drag $D = \tfrac12\rho C_dA\,v_x|v_x|$ at the centre of pressure (on the centre line,
at CoG height, `x_cop` ahead of the CoG). Wheels, 4 DOF:

$$J_w\dot\omega_i = T_{w,i} - T_{b,i} - T_{rr,i} - R_{eff}F_{x,i}.$$

- **Loads** (quasi-static): static weight split by $l_f, l_r$; downforce
  $\tfrac12\rho C_lA v_x^2$ split by the CoP, front share $(l_r + x_{cop})/L$; longitudinal
  transfer $\pm h(m a_x + D)/(2L)$ per wheel (rear +), i.e. the pitch moment of the tire forces
  at the ground with inertia and drag at CoG height; lateral transfer $\lambda_f m a_y h/(2s_f)$
  per front wheel and $(1-\lambda_f) m a_y h/(2s_r)$ per rear wheel, outer (left for $a_y$ > 0)
  wheels gaining (roll axis on the ground, no roll centres; [ASSUMED] TVS_SPEC 1).
  **Algebraic loop:** the loads need $a_x, a_y$, which need the tire forces, which need the
  loads. The state carries the CoG acceleration of the previous substep (`ax`, `ay`), so the
  loads lag by one substep (2.5 ms) — a first-order effect that vanishes with the step size and
  is far faster than a real suspension. A load may go negative (wheel lift): the tire then gives
  zero force and the rolling resistance uses $\max(F_z, 0)$; the transfer is not redistributed.
- **Motors** (TVS_SPEC 1, 7): the command (N·m at the motor shaft) is clipped to
  $[-\min(T_{max}, P\eta_m/|\omega_m|),\ \min(T_{max}, P\eta_m/|\omega_m|, T_{RPM})]$
  ($P$ = 15 kW electrical per motor, so $P\eta_m$ mechanical; `motor_rpm_torque_limit`), then
  follows a first-order lag with time constant `tau_motor` (exact discretisation; 0 = none),
  then is clipped again to the limits at the current speed. $\omega_m = g_r\omega$.
- **Gearbox:** $T_w = g_r\eta T_m$ with $\eta = \eta_{gb}$ when the motor drives
  ($T_m\omega \ge 0$) and $1/\eta_{gb}$ when the wheel back-drives it (regeneration): the loss is
  always taken from the power flowing through.
- **Battery:** $P_{batt} = T_m\omega_m/\eta_m$ when motoring, $T_m\omega_m\eta_m$ when
  regenerating (negative = charging). No battery limit here (that is the controller's, TVS_SPEC 7).
- **Brakes** (TVS_SPEC 5): $T_b = c\,P_b\,\phi(\omega)$ with $c$ = 61.3278 (front) and
  40.5366 N·m/MPa (rear), and the fade $\phi(\omega) = \mathrm{sign}(\omega)\,
  \mathrm{smoothstep}((|\omega| - \omega_{off} + w/2)/w)$: 0 for $|\omega| \le
  \omega_{off} - w/2$, 1 above $\omega_{off} + w/2$, ½ at PER's threshold $\omega_{off}$ = 5 rad/s
  (default width $w$ = 5 rad/s). C¹, odd in ω, so the brake always opposes rotation and never
  drives a wheel backwards; gradients are finite everywhere.
- **Rolling resistance** [ASSUMED $c_{rr}$ = 0.015]: a wheel torque
  $T_{rr} = c_{rr}\max(F_z,0)R_{eff}\tanh(\omega/\omega_{rr})$, $\omega_{rr}$ = 1 rad/s
  (a smooth sign so it vanishes at rest instead of pushing the car backwards).
- **Tires:** `tire.tire_forces` with the plant's own `TireParams`, per-wheel road friction scale
  `mu_road` (default 2/3 on every wheel, TVS_SPEC 4 Decision; split-μ = different values), slip
  angle and slip ratio as in `kinematics.wheel_slip` (standstill regularisation at `v_reg`).

## Integration scheme and why

The wheel spin is very stiff: $\partial\dot\omega/\partial\omega \approx -R'(0)k_xR_{eff}^2/
(J_w v)$, about −200 1/s at 30 m/s, −1300 1/s at 5 m/s and −26 000 1/s near standstill (the slip
denominator is held at ≥ 0.25 m/s by the regularisation). The body is stiff too at walking
speed: the lateral and yaw modes scale like $C/(mv)$ (≈ −1600 1/s at rest with a sideways
velocity, e.g. at the end of a split-μ stop) and the longitudinal body mode couples to the wheel
through the same slip stiffness. An explicit scheme would need steps of ~10 µs.

`step` therefore uses a **linearly implicit Rosenbrock method, ROS2** (Verwer, Spee, Blom,
Hundsdorfer, SIAM J. Sci. Comput. 20, 1999; γ = 1 + 1/√2) on the 7 velocity states
$y = (v_x, v_y, r, \omega_{1..4})$:

$$(I - \gamma hJ)k_1 = f(y_n),\quad (I - \gamma hJ)k_2 = f(y_n + hk_1) - 2k_1,\quad
y_{n+1} = y_n + \tfrac32hk_1 + \tfrac12hk_2,$$

with $J = \partial f/\partial y$ the Jacobian of the tire, brake, rolling-resistance, drag and
Coriolis terms at fixed loads and motor torques. $J$ is built from 4 forward-mode JVPs
(`jax.linearize`) of the per-wheel force function, with tangents $\partial/\partial v_x$,
$\partial/\partial v_y$, $\partial/\partial r$ and $\partial/\partial\omega_i$ (each wheel's
forces depend only on its own ω, so one tangent gives all four diagonal entries), assembled into
7×7 and factorised once (LU) for both stages. Why: no explicit method is usable (above); the
linearly implicit schemes need no Newton iteration (fixed cost, differentiable, vmap-friendly);
ROS2 is L-stable and second order for *any* matrix J (a W-method), so the guard below does not
cost accuracy. Per substep: 2 force evaluations + 4 tangents + one 7×7 LU. `integrator="euler"`
selects the first-order linearly implicit Euler method ($(I - hJ)\Delta = hf$), ~20 % cheaper
and less accurate (kept for comparison). Guard: a positive wheel diagonal (tire past its peak,
$\partial F_x/\partial S < 0$, a spinning wheel) is removed from $J$ (that part is then
explicit) so $I - \gamma hJ$ never becomes singular. Positions and heading use the trapezoidal
rule on the velocities. The loads, lagged by one substep, and the piecewise motor limits make
the overall convergence first order in h with a small constant.

Each call of `step(params, state, inputs, dt)` holds the inputs constant (zero-order hold, the
controller period, TVS_SPEC 1: 15 ms) and takes `params.n_substeps` equal substeps (default 6,
h = 2.5 ms at dt = 15 ms). Measured in float64 (tests/test_dynamics.py and the report):
halving h to 1.25 ms changes launch KPIs (speed and distance after 4 s) by < 0.01 %, a steady
turn's yaw rate and lateral acceleration by < 0.01 %, and the peak yaw rate and peak sideslip
velocity of a near-limit 60° step steer at 20 m/s by 0.05 % and 0.2 % (linearly implicit Euler:
0.3 % and 0.85 %). Stable (no NaN, no oscillation) at h = 7.5 ms on the test manoeuvres; not at
h = 15 ms (one substep) for a car spinning at walking speed.

**Energy bookkeeping.** Every loss power is evaluated with the forces the integrator actually
applied in the substep ($\Delta/h = \tfrac12[f(y_n) + \gamma hJk_1] + \tfrac12[f(y^*) +
\gamma hJk_2]$, i.e. the mean of the two linearised stage forces) and the substep-average
velocities, so $E_{batt} = \Delta E_{kin} + E_{slip} + E_{aero} + E_{rr} + E_{brake} + E_{gb} +
E_{motor}$ holds up to the second-order work of the discretised Coriolis terms (tested).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from tvsjax._errors import UserError
from tvsjax._numerics import safe_sqrt, smooth_abs
from tvsjax.kinematics import V_REG, Geometry
from tvsjax.steering import SteeringParams, wheel_steer
from tvsjax.surface import Surface, road_scales
from tvsjax.tire import TireParams, tire_forces

# --- motor RPM curve (TVS_SPEC 7) -------------------------------------------------------------

RPM_KNEE = 7000.0
"""Motor speed [rpm] below which the current limit is I_max = 70 A (TVS_SPEC 7)."""
I_MAX = 70.0
"""Phase-current limit [A] below the knee (TVS_SPEC 7)."""
RPM_MAX = 10452.0
"""Speed [rpm] at which the current limit reaches 0 (TVS_SPEC 7)."""
_A_V, _B_V = 0.2667, -66.353
_A_T, _B_T, _C_T = -0.0987, 45.799, -129.65


def motor_rpm_torque_limit(omega_m: ArrayLike) -> Array:
    r"""Speed-dependent motor torque limit $T_{RPM}$ [N·m] of TVS_SPEC 7, for motor speed
    `omega_m` [rad/s] (any shape; the magnitude is used).

    $I_{max} = \min\big(70,\ (-b_v - \sqrt{b_v^2 - 4a_v(10452 - n_m)})/(2a_v)\big)$ A with $n_m$ in
    rpm, and $T_{RPM} = \max\big((a_tI_{max}^2 + b_tI_{max} + c_t)/100,\ 0\big)$ (the fit is in
    N·cm). Values: 25.9 N·m up to 7114 rpm, 17.4 at 8000, 9.2 at 9000, 1.9 at 10000, 0 from
    about 10440 rpm on.

    **Decision:** the spec switches to the root formula at exactly 7000 rpm, where it gives 74 A
    (27.2 N·m), a step up from 25.9 N·m. Taking the minimum of the two current limits makes the
    curve continuous (it joins at 7114 rpm); the two differ only between 7000 and 7114 rpm and
    only above the 25 N·m torque limit, so no applied torque changes. Below 6325 rpm the root's
    discriminant is negative; `safe_sqrt` keeps value and gradient finite there (the 70 A branch
    is selected anyway). Continuous, piecewise smooth, finite gradients everywhere.
    """
    n = jnp.abs(jnp.asarray(omega_m)) * (60.0 / (2.0 * math.pi))
    disc = _B_V * _B_V - 4.0 * _A_V * (RPM_MAX - n)
    root = (-_B_V - safe_sqrt(disc)) / (2.0 * _A_V)
    i_max = jnp.minimum(I_MAX, root)
    return jnp.maximum((_A_T * i_max * i_max + _B_T * i_max + _C_T) / 100.0, 0.0)


INTEGRATORS = ("ros2", "euler")
"""Substep schemes: linearly implicit ROS2 (default, 2nd order) and linearly implicit Euler."""
_ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)

# --- parameters -------------------------------------------------------------------------------


def _scalar(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


def _per_wheel(x: ArrayLike) -> Array:
    return jnp.broadcast_to(jnp.asarray(x, dtype=float), (4,))


_SCALARS = (
    "mass",
    "h_cg",
    "izz",
    "cda",
    "cla",
    "x_cop",
    "rho_air",
    "g",
    "roll_split_front",
    "c_rr",
    "omega_rr",
    "r_eff",
    "eta_gb",
    "eta_m",
    "t_max",
    "p_max",
    "tau_motor",
    "brake_omega_off",
    "brake_fade_width",
    "v_reg",
)
_WHEELS = ("j_wheel", "gear", "brake_coef", "mu_road")


class PlantParams(eqx.Module):
    """All parameters of the plant (the car), as array leaves; PER22 defaults in `per22()`.

    Scalars (shape ()):

    - `mass` [kg] 296 incl. a 60 kg driver [ASSUMED, TVS_SPEC 1]; `h_cg` CoG height [m] 0.295
      [ASSUMED]; `izz` yaw inertia [kg·m²] 209.3 [ASSUMED] (the controller's J = 75 is separate).
    - `cda`, `cla` drag and downforce area [m²] 1.174, 2.157 [ASSUMED]; `x_cop` centre of
      pressure ahead of the CoG [m] 0 [ASSUMED]; `rho_air` [kg/m³] 1.225; `g` [m/s²] 9.81.
    - `roll_split_front` front share of the roll stiffness [-] 0.5 [ASSUMED].
    - `c_rr` rolling resistance coefficient [-] 0.015 [ASSUMED]; `omega_rr` [rad/s] 1.0, the
      width of its smooth sign.
    - `r_eff` effective tire radius [m] 0.2228169 [DOC].
    - `eta_gb` gearbox efficiency 0.97, `eta_m` motor efficiency 0.85 [DOC].
    - `t_max` motor torque limit [N·m] 25, `p_max` electrical power limit per motor [W] 15000
      [DOC]; `tau_motor` first-order torque lag [s] 0 (0 = no lag).
    - `brake_omega_off` [rad/s] 5 (PER's brake cut-out speed), `brake_fade_width` [rad/s] 5
      (module docstring, Brakes).
    - `v_reg` [m/s] 0.5, the standstill regularisation speed of the slip quantities
      (`kinematics.V_REG`).

    Per wheel (shape (4,), order FL, FR, RL, RR; a scalar broadcasts):

    - `j_wheel` spin inertia of wheel + rotor + reflected drivetrain [kg·m²] 0.25 [ASSUMED].
    - `gear` motor:wheel ratio [6.63043, 6.63043, 7.95652, 7.95652] [DOC].
    - `brake_coef` [N·m/MPa] [61.3278, 61.3278, 40.5366, 40.5366] [DOC, TVS_SPEC 5].
    - `mu_road` road friction scale on μ_x and μ_y [-] 2/3 (TVS_SPEC 4 Decision).

    Sub-models: `geometry` (`Geometry`), `tire` (`TireParams`), `steering` (`SteeringParams`),
    the plant's own copies. Static: `n_substeps`, the number of integrator substeps per `step`.

    `surface` (`tvsjax.surface.Surface`): road surface under each wheel (friction and stiffness
    scale, per wheel and by ground position); it multiplies `mu_road`. Default
    `Surface.uniform()`: dry asphalt, scales 1, numerically identical to the plant without a
    surface model, and its leaves can be swept or differentiated like any other.
    """

    mass: Array
    h_cg: Array
    izz: Array
    cda: Array
    cla: Array
    x_cop: Array
    rho_air: Array
    g: Array
    roll_split_front: Array
    c_rr: Array
    omega_rr: Array
    r_eff: Array
    eta_gb: Array
    eta_m: Array
    t_max: Array
    p_max: Array
    tau_motor: Array
    brake_omega_off: Array
    brake_fade_width: Array
    v_reg: Array
    j_wheel: Array
    gear: Array
    brake_coef: Array
    mu_road: Array
    geometry: Geometry
    tire: TireParams
    steering: SteeringParams
    n_substeps: int = eqx.field(static=True)
    integrator: str = eqx.field(static=True)
    surface: Surface | None = None

    def __init__(
        self,
        *,
        mass: ArrayLike = 296.0,
        h_cg: ArrayLike = 0.295,
        izz: ArrayLike = 209.3,
        cda: ArrayLike = 1.174,
        cla: ArrayLike = 2.157,
        x_cop: ArrayLike = 0.0,
        rho_air: ArrayLike = 1.225,
        g: ArrayLike = 9.81,
        roll_split_front: ArrayLike = 0.5,
        c_rr: ArrayLike = 0.015,
        omega_rr: ArrayLike = 1.0,
        r_eff: ArrayLike = 0.2228169,
        eta_gb: ArrayLike = 0.97,
        eta_m: ArrayLike = 0.85,
        t_max: ArrayLike = 25.0,
        p_max: ArrayLike = 15000.0,
        tau_motor: ArrayLike = 0.0,
        brake_omega_off: ArrayLike = 5.0,
        brake_fade_width: ArrayLike = 5.0,
        v_reg: ArrayLike = V_REG,
        j_wheel: ArrayLike = 0.25,
        gear: ArrayLike = (6.63043, 6.63043, 7.95652, 7.95652),
        brake_coef: ArrayLike = (61.3278, 61.3278, 40.5366, 40.5366),
        mu_road: ArrayLike = 2.0 / 3.0,
        geometry: Geometry | None = None,
        tire: TireParams | None = None,
        steering: SteeringParams | None = None,
        n_substeps: int = 6,
        integrator: str = "ros2",
        surface: Surface | None = None,
    ):
        loc = locals()
        for name in _SCALARS:
            setattr(self, name, _scalar(loc[name]))
        for name in _WHEELS:
            setattr(self, name, _per_wheel(loc[name]))
        self.geometry = Geometry.per22() if geometry is None else geometry
        self.tire = TireParams.per22() if tire is None else tire
        self.steering = SteeringParams.per22() if steering is None else steering
        self.n_substeps = int(n_substeps)
        self.integrator = str(integrator)
        self.surface = Surface.uniform() if surface is None else surface

    def __check_init__(self):
        if self.n_substeps < 1:
            raise UserError(f"PlantParams.n_substeps must be >= 1, got {self.n_substeps}")
        if self.integrator not in INTEGRATORS:
            raise UserError(
                f"PlantParams.integrator must be one of {INTEGRATORS}, got {self.integrator!r}"
            )

    @classmethod
    def per22(cls, **overrides) -> PlantParams:
        """The PER22 car (TVS_SPEC 1, with the documented [ASSUMED] values); keyword overrides."""
        return cls(**overrides)

    def check(self) -> PlantParams:
        """Eager range check of concrete values (not for use under jit); returns self.

        Raises `UserError` naming the field, its value and the allowed range.
        """
        rules = {
            "mass": (0.0, None),
            "h_cg": (0.0, None),
            "izz": (0.0, None),
            "cda": (0.0, None),
            "rho_air": (0.0, None),
            "g": (0.0, None),
            "r_eff": (0.0, None),
            "j_wheel": (0.0, None),
            "gear": (0.0, None),
            "eta_gb": (0.0, 1.0),
            "eta_m": (0.0, 1.0),
            "t_max": (0.0, None),
            "p_max": (0.0, None),
            "omega_rr": (0.0, None),
            "brake_fade_width": (0.0, None),
            "v_reg": (0.0, None),
        }
        closed = {
            "roll_split_front": (0.0, 1.0),
            "c_rr": (0.0, None),
            "tau_motor": (0.0, None),
            "brake_omega_off": (0.0, None),
            "brake_coef": (0.0, None),
            "mu_road": (0.0, None),
            "cla": (None, None),
            "x_cop": (None, None),
        }
        import numpy as np

        for name, (lo, hi) in {**rules, **closed}.items():
            v = np.asarray(getattr(self, name))
            strict = name in rules
            bad = ~np.isfinite(v)
            if lo is not None:
                bad |= (v <= lo) if strict else (v < lo)
            if hi is not None:
                bad |= v > hi
            if np.any(bad):
                lo_s = "-inf" if lo is None else lo
                hi_s = "inf" if hi is None else hi
                br = "(" if strict else "["
                raise UserError(
                    f"PlantParams.{name} = {v.tolist()} is outside the allowed range "
                    f"{br}{lo_s}, {hi_s}]"
                )
        return self


# --- state, input, output ---------------------------------------------------------------------


class PlantState(eqx.Module):
    """State of one vehicle (all array leaves; float dtype of the current JAX mode).

    - `x`, `y` [m], `psi` [rad]: CoG position and heading in the ground frame (X forward at the
      start, Y right, ψ > 0 clockwise).
    - `vx`, `vy` [m/s], `r` [rad/s]: CoG velocity in body axes and yaw rate (r > 0 right turn).
    - `omega` (4,) [rad/s]: wheel spin, > 0 rolling forward.
    - `motor_torque` (4,) [N·m at the motor shaft]: actual (lagged, limited) motor torque.
    - `ax`, `ay` [m/s²]: CoG acceleration of the last substep (external force / mass, body
      axes; what an accelerometer at the CoG reads), used by the quasi-static load transfer to
      break the algebraic loop (module docstring).
    - energy integrals [J] since the start: `e_batt` (battery energy drawn, net of regen),
      `e_slip` (tire slip), `e_aero` (drag), `e_rr` (rolling resistance), `e_brake`, `e_gb`
      (gearbox), `e_motor` (motor losses).
    """

    x: Array
    y: Array
    psi: Array
    vx: Array
    vy: Array
    r: Array
    omega: Array
    motor_torque: Array
    ax: Array
    ay: Array
    e_batt: Array
    e_slip: Array
    e_aero: Array
    e_rr: Array
    e_brake: Array
    e_gb: Array
    e_motor: Array

    @classmethod
    def at_rest(cls) -> PlantState:
        """The car standing still at the origin, heading along X."""
        return cls.initial(0.0)

    @classmethod
    def initial(
        cls, vx0: ArrayLike = 0.0, params: PlantParams | None = None, vy0=0.0, r0=0.0
    ) -> PlantState:
        """Rolling straight at `vx0` [m/s] with free-rolling wheels ω = vx0/R_eff (and optional
        `vy0` [m/s], `r0` [rad/s]; the wheels then roll at their own contact speeds)."""
        r_eff = PlantParams.per22().r_eff if params is None else params.r_eff
        geo = Geometry.per22() if params is None else params.geometry
        z = jnp.zeros((), dtype=float)
        vx0, vy0, r0 = _scalar(vx0), _scalar(vy0), _scalar(r0)
        _, py = geo.positions()
        omega = (vx0 - r0 * py) / r_eff
        return cls(
            x=z,
            y=z,
            psi=z,
            vx=vx0,
            vy=vy0,
            r=r0,
            omega=omega,
            motor_torque=jnp.zeros(4, dtype=float),
            ax=z,
            ay=z,
            e_batt=z,
            e_slip=z,
            e_aero=z,
            e_rr=z,
            e_brake=z,
            e_gb=z,
            e_motor=z,
        )


class PlantInput(eqx.Module):
    """Inputs held constant over one `step` (zero-order hold).

    - `steer` () [rad]: steering-wheel angle, > 0 clockwise (right turn); converted to wheel
      angles by the plant's `SteeringParams` (TVS_SPEC 2).
    - `torque` (4,) [N·m at the motor shaft]: motor torque command, FL, FR, RL, RR.
    - `brake` () [MPa]: brake-line pressure (negative values are treated as 0).

    A scalar `torque` is broadcast to the four motors; for a time sequence (`simulate_open_loop`)
    give `steer` (T,), `torque` (T, 4), `brake` (T,).
    """

    steer: Array
    torque: Array
    brake: Array

    def __init__(self, steer: ArrayLike = 0.0, torque: ArrayLike = 0.0, brake: ArrayLike = 0.0):
        self.steer = jnp.asarray(steer, dtype=float)
        torque = jnp.asarray(torque, dtype=float)
        self.torque = jnp.broadcast_to(torque, (4,)) if torque.ndim == 0 else torque
        self.brake = jnp.asarray(brake, dtype=float)


class PlantOutput(eqx.Module):
    """What `step` reports besides the state.

    Per wheel (4,), from the last substep of the step (the forces the integrator applied in
    it, module docstring; the loads it used; slip angle and ratio at the end state):

    - `fz` [N] normal load; `alpha` [rad] slip angle; `slip` [-] SAE slip ratio;
    - `fx`, `fy` [N] tire forces in wheel axes; `steer` [rad] wheel steer angle;
    - `omega_m` [rad/s] motor speed $g_r\\omega$; `motor_torque` [N·m] applied motor torque;
      `wheel_torque` [N·m] drive torque at the wheel; `brake_torque` [N·m] (magnitude with the
      sign of ω, i.e. opposing rotation).

    Scalars: `ax`, `ay` [m/s²] CoG acceleration in body axes (force/mass), `yaw_acc` [rad/s²].

    Powers [W], means over the step (energy increment / dt): `p_batt` (battery, > 0
    discharging), `p_slip` (tire slip), `p_aero` (drag), `p_rr` (rolling resistance), `p_gb`
    (gearbox), `p_motor` (motor), `p_brake` (brakes). All losses are >= 0 in normal operation.
    """

    fz: Array
    alpha: Array
    slip: Array
    fx: Array
    fy: Array
    steer: Array
    omega_m: Array
    motor_torque: Array
    wheel_torque: Array
    brake_torque: Array
    ax: Array
    ay: Array
    yaw_acc: Array
    p_batt: Array
    p_slip: Array
    p_aero: Array
    p_rr: Array
    p_gb: Array
    p_motor: Array
    p_brake: Array


# --- stages -----------------------------------------------------------------------------------


def wheel_loads(params: PlantParams, vx: ArrayLike, ax: ArrayLike, ay: ArrayLike) -> Array:
    """Quasi-static normal loads [N], shape (4,) (module docstring, Loads; TVS_SPEC 1).

    `vx` [m/s] body forward speed (for downforce and drag), `ax`, `ay` [m/s²] CoG acceleration.
    """
    p, geo = params, params.geometry
    wb = geo.lf + geo.lr
    q = 0.5 * p.rho_air * jnp.square(vx)
    down = q * p.cla
    drag = q * p.cda * jnp.sign(vx)
    front = 0.5 * (p.mass * p.g * geo.lr + down * (geo.lr + p.x_cop)) / wb
    rear = 0.5 * (p.mass * p.g * geo.lf + down * (geo.lf - p.x_cop)) / wb
    dlong = 0.5 * p.h_cg * (p.mass * ax + drag) / wb
    mh_ay = p.mass * ay * p.h_cg
    dlat_f = p.roll_split_front * mh_ay / (2.0 * geo.sf)
    dlat_r = (1.0 - p.roll_split_front) * mh_ay / (2.0 * geo.sr)
    return jnp.stack(
        [
            front - dlong + dlat_f,
            front - dlong - dlat_f,
            rear + dlong + dlat_r,
            rear + dlong - dlat_r,
        ]
    )


def motor_torque_limits(params: PlantParams, omega_m: ArrayLike) -> tuple[Array, Array]:
    """Lower and upper motor torque limit [N·m] at motor speed `omega_m` [rad/s] (TVS_SPEC 7):
    ±min(t_max, p_max·η_m/|ω_m|), and the upper one also min(·, T_RPM) (`motor_rpm_torque_limit`).
    The power limit is evaluated with |ω_m| floored at 1 rad/s (where it is ≥ 12.75 kN·m and
    inactive), which keeps the division safe."""
    w = jnp.maximum(jnp.abs(omega_m), 1.0)
    t_pow = jnp.minimum(params.t_max, params.p_max * params.eta_m / w)
    return -t_pow, jnp.minimum(t_pow, motor_rpm_torque_limit(omega_m))


def _smoothstep(u: Array) -> Array:
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def brake_fade(params: PlantParams, omega: ArrayLike) -> Array:
    """Brake fade φ(ω) ∈ [−1, 1]: odd, C¹, 0 for |ω| <= ω_off − w/2, ±1 above ω_off + w/2
    (TVS_SPEC 5, smoothed; module docstring)."""
    omega = jnp.asarray(omega)
    u = (jnp.abs(omega) - params.brake_omega_off) / params.brake_fade_width + 0.5
    return jnp.sign(omega) * _smoothstep(u)


class _Wheel(eqx.Module):
    """Per-wheel quantities (each (4,)) that depend on the velocity states."""

    fx: Array
    fy: Array
    fxb: Array
    fyb: Array
    t_brake: Array
    t_rr: Array


def _wheel_forces(params, fz, steer, p_brake, vx4, vy4, r4, om, road=None):
    """Forces and resisting torques of each wheel; wheel i depends on (vx4[i], vy4[i], r4[i],
    om[i]) only, so one JVP with all-ones tangents gives every wheel's own partial derivative.

    Slip angle and slip ratio are `kinematics.wheel_slip`'s formulas (TVS_SPEC 3), evaluated
    per wheel.
    """
    px, py = params.geometry.positions()
    vix = vx4 - r4 * py
    viy = vy4 + r4 * px
    c, s = jnp.cos(steer), jnp.sin(steer)
    v_long = vix * c + viy * s
    v_lat = -vix * s + viy * c
    den = smooth_abs(v_long, params.v_reg)
    alpha = -jnp.arctan2(v_lat, den)
    slip = (params.r_eff * om - v_long) / den
    mu, stiff = (params.mu_road, None) if road is None else road  # road: surface.road_scales
    fx, fy = tire_forces(params.tire, fz, alpha, slip, mu, stiffness_scale=stiff)
    t_brake = params.brake_coef * jnp.maximum(p_brake, 0.0) * brake_fade(params, om)
    t_rr = params.c_rr * jnp.maximum(fz, 0.0) * params.r_eff * jnp.tanh(om / params.omega_rr)
    wheel = _Wheel(
        fx=fx, fy=fy, fxb=fx * c - fy * s, fyb=fx * s + fy * c, t_brake=t_brake, t_rr=t_rr
    )
    return wheel, (alpha, slip)


def _drag(params, vx):
    """Aero drag D [N] (> 0 opposing forward motion) and dD/dvx."""
    k = 0.5 * params.rho_air * params.cda
    return k * vx * jnp.abs(vx), 2.0 * k * jnp.abs(vx)


def _gear_eff(params, torque_m, omega):
    """Gearbox efficiency in the direction of power flow: η when driving, 1/η when back-driven."""
    return jnp.where(torque_m * omega >= 0.0, params.eta_gb, 1.0 / params.eta_gb)


def _rates(params, y, w: _Wheel, t_wheel, drag):
    """f(y): time derivatives of (vx, vy, r, ω1..4) for given per-wheel forces."""
    px, py = params.geometry.positions()
    vx, vy, r = y[0], y[1], y[2]
    ax = (jnp.sum(w.fxb) - drag) / params.mass
    ay = jnp.sum(w.fyb) / params.mass
    yaw_acc = jnp.sum(px * w.fyb - py * w.fxb) / params.izz
    om_dot = (t_wheel - w.t_brake - w.t_rr - params.r_eff * w.fx) / params.j_wheel
    return jnp.concatenate([jnp.stack([ax + r * vy, ay - r * vx, yaw_acc]), om_dot])


def _solve_arrow(jac, c, rhs):
    """Solve (I − c·J)x = rhs for the 7×7 Jacobian with a diagonal wheel block.

    `jac` = (J_bb (3, 3), J_bw (3, 4), J_wb (4, 3), J_ww diagonal (4,)). The wheel unknowns are
    eliminated (their pivots 1 − c·J_ww >= 1 after the guard), leaving a 3×3 Schur complement
    solved by the adjugate (Cramer's rule): no pivoting, fixed small cost, quick to compile and
    to differentiate in reverse mode.
    """
    j_bb, j_bw, j_wb, j_ww = jac
    m_bb = jnp.eye(3, dtype=rhs.dtype) - c * j_bb
    m_bw, m_wb = -c * j_bw, -c * j_wb
    d = 1.0 - c * j_ww
    rb, rw = rhs[:3], rhs[3:]
    s = m_bb - (m_bw / d) @ m_wb
    x_b = _solve3(s, rb - m_bw @ (rw / d))
    x_w = (rw - m_wb @ x_b) / d
    return jnp.concatenate([x_b, x_w])


def _solve3(a, b):
    """x = a⁻¹b for a 3×3 matrix by the adjugate."""
    c0 = jnp.cross(a[1], a[2])
    c1 = jnp.cross(a[2], a[0])
    c2 = jnp.cross(a[0], a[1])
    det = jnp.dot(a[0], c0)
    return (c0 * b[0] + c1 * b[1] + c2 * b[2]) / det


def _substep(params: PlantParams, state: PlantState, inputs: PlantInput, steer, h):
    p = params
    px, py = p.geometry.positions()
    y0 = jnp.concatenate([jnp.stack([state.vx, state.vy, state.r]), state.omega])
    fz = wheel_loads(p, state.vx, state.ax, state.ay)
    road = road_scales(p.surface, p.mu_road, p.geometry, state.x, state.y, state.psi)

    # motors: clip, lag (exact first-order discretisation), clip at the current speed
    omega_m = p.gear * state.omega
    lo, hi = motor_torque_limits(p, omega_m)
    target = jnp.clip(inputs.torque, lo, hi)
    tau_pos = p.tau_motor > 0
    decay = jnp.where(tau_pos, jnp.exp(-h / jnp.where(tau_pos, p.tau_motor, 1.0)), 0.0)
    t_m = jnp.clip(target + decay * (state.motor_torque - target), lo, hi)
    eff = _gear_eff(p, t_m, state.omega)
    t_wheel = p.gear * eff * t_m

    # forces and their partial derivatives (4 tangents: vx, vy, r, own ω)
    ones4 = jnp.ones(4, dtype=y0.dtype)

    def forces(y):
        return _wheel_forces(
            p, fz, steer, inputs.brake, y[0] * ones4, y[1] * ones4, y[2] * ones4, y[3:], road
        )[0]

    def forces4(vx4, vy4, r4, om):
        return _wheel_forces(p, fz, steer, inputs.brake, vx4, vy4, r4, om, road)[0]

    primals = (state.vx * ones4, state.vy * ones4, state.r * ones4, state.omega)
    w0, lin = jax.linearize(forces4, *primals)
    eye = jnp.eye(4, dtype=y0.dtype)
    tangents = tuple(eye[:, j : j + 1] * ones4 for j in range(4))
    dw = jax.vmap(lin)(*tangents)  # each field (4 directions, 4 wheels)

    # guard: a wheel whose own-spin derivative is positive (tire past its peak) gets a modified
    # dF_x/dω that makes it 0, so I − γhJ stays regular (W-method: the order is kept)
    m, izz, jw = p.mass, p.izz, p.j_wheel
    d_own = -(dw.t_brake[3] + dw.t_rr[3] + p.r_eff * dw.fx[3]) / jw
    e = jnp.maximum(d_own, 0.0) * jw / p.r_eff
    cs, sn = jnp.cos(steer), jnp.sin(steer)
    dw = eqx.tree_at(
        lambda d: (d.fx, d.fxb, d.fyb),
        dw,
        (dw.fx.at[3].add(e), dw.fxb.at[3].add(e * cs), dw.fyb.at[3].add(e * sn)),
    )

    # Jacobian, 7x7: columns vx, vy, r from the first three directions, ω_i from the fourth
    d_ax = jnp.sum(dw.fxb, axis=1) / m  # (4 dirs,)
    d_ay = jnp.sum(dw.fyb, axis=1) / m
    d_yaw = jnp.sum(px * dw.fyb - py * dw.fxb, axis=1) / izz
    d_om = -(dw.t_brake + dw.t_rr + p.r_eff * dw.fx) / jw  # (4 dirs, 4 wheels)
    vx, vy, r = state.vx, state.vy, state.r
    drag0, ddrag = _drag(p, vx)
    zero = jnp.zeros((), dtype=y0.dtype)
    body_body = jnp.stack(
        [
            d_ax[:3] + jnp.stack([-ddrag / m, r, vy]),
            d_ay[:3] + jnp.stack([-r, zero, -vx]),
            d_yaw[:3],
        ]
    )
    body_wheel = jnp.stack([dw.fxb[3] / m, dw.fyb[3] / m, (px * dw.fyb[3] - py * dw.fxb[3]) / izz])
    jac = (body_body, body_wheel, d_om[:3].T, d_om[3])  # arrow structure: wheel block diagonal

    def lin_w(w, z):
        """w + dW·z for a 7-vector z (per wheel: z[0:3] body, z[3+i] own spin)."""
        zw = jnp.concatenate([jnp.broadcast_to(z[:3, None], (3, 4)), z[None, 3:]])
        return jax.tree_util.tree_map(lambda q, dq: q + jnp.sum(dq * zw, axis=0), w, dw)

    f0 = _rates(p, y0, w0, t_wheel, drag0)
    if p.integrator == "euler":
        k1 = _solve_arrow(jac, h, f0)
        delta = h * k1
        w1 = lin_w(w0, delta)
        drag1 = drag0 + ddrag * delta[0]
    else:  # ROS2 (Verwer et al. 1999), gamma = 1 + 1/sqrt(2)
        gh = _ROS2_GAMMA * h
        k1 = _solve_arrow(jac, gh, f0)
        y_star = y0 + h * k1
        w_star = forces(y_star)
        drag_star, _ = _drag(p, y_star[0])
        k2 = _solve_arrow(jac, gh, _rates(p, y_star, w_star, t_wheel, drag_star) - 2 * k1)
        delta = h * (1.5 * k1 + 0.5 * k2)
        # applied (substep-mean) forces: Δ/h = ½[f(y0) + γhJk1] + ½[f(y*) + γhJk2]
        wa, wb = lin_w(w0, gh * k1), lin_w(w_star, gh * k2)
        w1 = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), wa, wb)
        drag1 = 0.5 * (drag0 + drag_star + ddrag * gh * (k1[0] + k2[0]))
    y1 = y0 + delta
    ax1 = (jnp.sum(w1.fxb) - drag1) / m
    ay1 = jnp.sum(w1.fyb) / m
    yaw_acc1 = jnp.sum(px * w1.fyb - py * w1.fxb) / izz

    # energy bookkeeping with substep-average velocities
    ya = 0.5 * (y0 + y1)
    vxa, vya, ra, oma = ya[0], ya[1], ya[2], ya[3:]
    c, s = jnp.cos(steer), jnp.sin(steer)
    vix, viy = vxa - ra * py, vya + ra * px
    v_long, v_lat = vix * c + viy * s, -vix * s + viy * c
    p_slip = w1.fx * (p.r_eff * oma - v_long) - w1.fy * v_lat
    p_mech = t_m * p.gear * oma
    p_gb = p_mech - t_wheel * oma
    p_batt = jnp.where(p_mech >= 0.0, p_mech / p.eta_m, p_mech * p.eta_m)
    p_motor = p_batt - p_mech

    # positions: trapezoidal rule on the ground-frame velocities
    psi1 = state.psi + h * ra
    cp0, sp0 = jnp.cos(state.psi), jnp.sin(state.psi)
    cp1, sp1 = jnp.cos(psi1), jnp.sin(psi1)
    x1 = state.x + 0.5 * h * (y0[0] * cp0 - y0[1] * sp0 + y1[0] * cp1 - y1[1] * sp1)
    yy1 = state.y + 0.5 * h * (y0[0] * sp0 + y0[1] * cp0 + y1[0] * sp1 + y1[1] * cp1)

    new = PlantState(
        x=x1,
        y=yy1,
        psi=psi1,
        vx=y1[0],
        vy=y1[1],
        r=y1[2],
        omega=y1[3:],
        motor_torque=t_m,
        ax=ax1,
        ay=ay1,
        e_batt=state.e_batt + h * jnp.sum(p_batt),
        e_slip=state.e_slip + h * jnp.sum(p_slip),
        e_aero=state.e_aero + h * drag1 * vxa,
        e_rr=state.e_rr + h * jnp.sum(w1.t_rr * oma),
        e_brake=state.e_brake + h * jnp.sum(w1.t_brake * oma),
        e_gb=state.e_gb + h * jnp.sum(p_gb),
        e_motor=state.e_motor + h * jnp.sum(p_motor),
    )
    extra = dict(
        fz=fz,
        fx=w1.fx,
        fy=w1.fy,
        motor_torque=t_m,
        wheel_torque=t_wheel,
        brake_torque=w1.t_brake,
        yaw_acc=yaw_acc1,
    )
    return new, extra


def step(
    params: PlantParams, state: PlantState, inputs: PlantInput, dt: ArrayLike
) -> tuple[PlantState, PlantOutput]:
    """Advance one vehicle by `dt` [s] with the inputs held constant (zero-order hold).

    Takes `params.n_substeps` linearly implicit (ROS2 by default) substeps of dt/n_substeps
    (module docstring: scheme and why). Pure; no Python control flow on traced values; safe under
    `jit`, `vmap` (over states, inputs and parameter leaves) and `grad`. The controller period
    is 15 ms (TVS_SPEC 1); the default 6 substeps then give h = 2.5 ms.

    Returns the new `PlantState` and a `PlantOutput` (end-of-step forces and kinematics,
    step-mean powers).
    """
    p = params
    h = jnp.asarray(dt, dtype=state.vx.dtype) / p.n_substeps
    steer = wheel_steer(p.steering, inputs.steer)

    def body(st, _):
        return _substep(p, st, inputs, steer, h)

    new, extras = jax.lax.scan(body, state, None, length=p.n_substeps)
    last = jax.tree_util.tree_map(lambda a: a[-1], extras)

    # end-of-step kinematics (slip angle and ratio at the new state, as the sensors see them)
    _, (alpha, slip) = _wheel_forces(
        p,
        last["fz"],
        steer,
        inputs.brake,
        new.vx * jnp.ones(4, dtype=new.vx.dtype),
        new.vy * jnp.ones(4, dtype=new.vx.dtype),
        new.r * jnp.ones(4, dtype=new.vx.dtype),
        new.omega,
    )
    dt_ = p.n_substeps * h
    out = PlantOutput(
        fz=last["fz"],
        alpha=alpha,
        slip=slip,
        fx=last["fx"],
        fy=last["fy"],
        steer=steer,
        omega_m=p.gear * new.omega,
        motor_torque=last["motor_torque"],
        wheel_torque=last["wheel_torque"],
        brake_torque=last["brake_torque"],
        ax=new.ax,
        ay=new.ay,
        yaw_acc=last["yaw_acc"],
        p_batt=(new.e_batt - state.e_batt) / dt_,
        p_slip=(new.e_slip - state.e_slip) / dt_,
        p_aero=(new.e_aero - state.e_aero) / dt_,
        p_rr=(new.e_rr - state.e_rr) / dt_,
        p_gb=(new.e_gb - state.e_gb) / dt_,
        p_motor=(new.e_motor - state.e_motor) / dt_,
        p_brake=(new.e_brake - state.e_brake) / dt_,
    )
    return new, out


def simulate_open_loop(
    params: PlantParams, state: PlantState, inputs: PlantInput, dt: ArrayLike
) -> tuple[PlantState, PlantOutput]:
    """Run `step` over a sequence of inputs with `lax.scan`.

    `inputs` is a `PlantInput` whose leaves have a leading time axis (steer (T,), torque (T, 4),
    brake (T,)); each entry is held for `dt` [s]. Returns the final state and the outputs
    stacked over time (leading axis T).
    """

    def body(st, u):
        return step(params, st, u, dt)

    return jax.lax.scan(body, state, inputs)


def kinetic_energy(params: PlantParams, state: PlantState) -> Array:
    """Kinetic energy [J]: body translation and yaw plus wheel spin,
    ½m(v_x² + v_y²) + ½I_z r² + Σ ½J_w ω²."""
    return (
        0.5 * params.mass * (jnp.square(state.vx) + jnp.square(state.vy))
        + 0.5 * params.izz * jnp.square(state.r)
        + 0.5 * jnp.sum(params.j_wheel * jnp.square(state.omega))
    )


def energy_losses(state: PlantState) -> Array:
    """Sum of all loss integrals [J] (slip, aero, rolling resistance, brakes, gearbox, motor)."""
    return state.e_slip + state.e_aero + state.e_rr + state.e_brake + state.e_gb + state.e_motor
