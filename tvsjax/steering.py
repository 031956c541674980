"""PER22 steering model: steering-wheel angle -> rack displacement -> tire angles (TVS_SPEC 2).

    x   = slope · 25.4 · ϑ                  rack displacement [mm], ϑ steering-wheel angle [deg]
    θ_r = S1·x³ + S2·x² + S3·x + S4         right tire angle [deg]
    θ_l = S1·x³ − S2·x² + S3·x − S4         left tire angle [deg]   (θ_l(x) = −θ_r(−x))

with slope = 0.00962 in/deg and S1..S4 = 7e−5, −0.0038, 0.6536, 0.1061 (the document's values;
TVS_SPEC 2 **Decision**). Signs (TVS_SPEC 0): ϑ > 0 clockwise, θ > 0 steers right. The cubic is
a fit valid for about |x| <= 30 mm (|ϑ| <= 123°); it is not clipped. The fit is in degrees and
millimetres, so the functions here take and return radians and convert at this boundary.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from tvsjax._param import param

_IN_TO_MM = 25.4


class SteeringParams(eqx.Module):
    """Steering-rack fit (array leaves, so a re-fit can be tuned or swept).

    - `slope` (): rack travel per steering-wheel degree [in/deg] (`steer_slope`).
    - `coef` (4,): [S1, S2, S3, S4] of the tire-angle cubic, x in mm, θ in deg.
    """

    slope: Array = param(0.00962, "in/deg", lo=0.0, plausible=(1e-4, 0.1),
                         doc="rack travel per steering-wheel degree", source="TVS_SPEC 2")
    coef: Array = param((7e-5, -0.0038, 0.6536, 0.1061), "deg(mm)", shape=(4,),
                        doc="S1..S4 of the tire-angle cubic (x in mm, angle in deg)",
                        source="TVS_SPEC 2")

    @classmethod
    def per22(cls) -> SteeringParams:
        """PER22's rack and tire-angle fit (TVS_SPEC 2)."""
        return cls()


def rack_displacement(params: SteeringParams, steer_wheel: ArrayLike) -> Array:
    """Rack displacement x [mm] for steering-wheel angle `steer_wheel` [rad] (TVS_SPEC 2)."""
    return params.slope * _IN_TO_MM * jnp.rad2deg(steer_wheel)


def tire_angles(params: SteeringParams, steer_wheel: ArrayLike) -> tuple[Array, Array]:
    """Front tire angles (θ_l, θ_r) [rad] for steering-wheel angle [rad]; any batch shape.

    Reverse Ackermann: at ϑ = +90° (right turn) θ_r = 13.39°, θ_l = 16.85° (TVS_SPEC 2 check).
    """
    x = rack_displacement(params, steer_wheel)
    s1, s2, s3, s4 = params.coef
    odd = s1 * x**3 + s3 * x
    even = s2 * x * x + s4
    return jnp.deg2rad(odd - even), jnp.deg2rad(odd + even)


def wheel_steer(params: SteeringParams, steer_wheel: ArrayLike) -> Array:
    """Steer angle of each wheel [rad], shape (..., 4) in order FL, FR, RL, RR (rears 0)."""
    theta_l, theta_r = tire_angles(params, steer_wheel)
    zero = jnp.zeros_like(theta_l)
    return jnp.stack([theta_l, theta_r, zero, zero], axis=-1)
