"""Linearly implicit one-step integrators of the plant's 7 velocity states (TVS_SPEC 5 plant,
`tvsjax.dynamics` module docstring): the `Linearisation` of one substep (f and W ≈ ∂f/∂y in
arrow form, solved by eliminating the 4 wheel unknowns), and the schemes as objects
(`LinearlyImplicitEuler`, `Ros2`), named "euler" and "ros2" in configuration files.

The plant builds a `Linearisation` (`dynamics.linearise`) and calls `integrator.step(lin,
rates, h)`; a scheme needs nothing else of the plant, so a new one is a new class here.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from tvsjax._errors import UserError

__all__ = ["INTEGRATORS", "Increment", "Integrator", "Linearisation", "LinearlyImplicitEuler",
           "Ros2", "integrator_from", "solve_arrow"]  # fmt: skip

_ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


def solve_arrow(jac, c, rhs):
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


class Linearisation(eqx.Module):
    """f and the matrix W ≈ ∂f/∂y of one substep, at its start y0 (7,) (module docstring).

    `w0` wheel forces at y0; `dw` their partials, each field (4 directions vx, vy, r, own ω;
    4 wheels), guarded; `jac` = W in arrow form for `solve_arrow`; `f0` = f(y0); `drag0`,
    `ddrag` drag and its slope. With `Integrator.frozen_jacobian` W is held constant under
    differentiation (see `linearise`).
    """

    w0: Any  # the plant's per-wheel force pytree (`dynamics`)
    dw: Any
    jac: tuple
    f0: Array
    drag0: Array
    ddrag: Array

    def solve(self, c, rhs) -> Array:
        """(I − c·W)⁻¹ rhs."""
        return solve_arrow(self.jac, c, rhs)

    def forces_along(self, w: Any, z: Array) -> Any:
        """w + dW·z for a 7-vector z (per wheel: z[0:3] body, z[3+i] own spin): the
        linearised forces the integrator applies."""
        zw = jnp.concatenate([jnp.broadcast_to(z[:3, None], (3, 4)), z[None, 3:]])
        return jax.tree_util.tree_map(lambda q, dq: q + jnp.sum(dq * zw, axis=0), w, self.dw)


class Increment(eqx.Module):
    """What an integrator step returns: `delta` (7,) the velocity increment over the substep,
    `applied` the per-wheel forces it applied (substep mean, for the energy bookkeeping and the
    accelerations), `drag` [N] the drag it applied."""

    delta: Array
    applied: Any
    drag: Array


class Integrator(eqx.Module):
    """A linearly implicit one-step scheme for the 7 velocity states (module docstring).

    `step(lin, rates, h)` advances by h [s] from the `Linearisation` `lin` at y0, calling
    `rates(dy) -> (f(y0 + dy), wheel forces, drag)` for any further stage it needs.
    `frozen_jacobian` (static, default False): hold W constant under differentiation
    (`linearise`). Instances with equal settings compare and hash equal (they are static in
    `PlantParams`, so they key the compilation cache).
    """

    frozen_jacobian: bool = eqx.field(static=True, default=False)
    name: ClassVar[str]

    @abc.abstractmethod
    def step(self, lin: Linearisation, rates, h) -> Increment:
        """Advance by h [s] (see the class docstring)."""


class LinearlyImplicitEuler(Integrator):
    """First order: (I − hW)Δ = h f(y0) ("euler" in configuration files)."""

    name: ClassVar[str] = "euler"

    def step(self, lin: Linearisation, rates, h) -> Increment:
        k1 = lin.solve(h, lin.f0)
        delta = h * k1
        return Increment(
            delta=delta,
            applied=lin.forces_along(lin.w0, delta),
            drag=lin.drag0 + lin.ddrag * delta[0],
        )


class Ros2(Integrator):
    """ROS2 (Verwer, Spee, Blom, Hundsdorfer 1999), γ = 1 + 1/√2, second order and L-stable for
    any W ("ros2" in configuration files; the default):
    (I − γhW)k₁ = f(y0), (I − γhW)k₂ = f(y0 + hk₁) − 2k₁, Δ = h(3/2 k₁ + 1/2 k₂).
    Applied forces: Δ/h = ½[f(y0) + γhWk₁] + ½[f(y*) + γhWk₂]."""

    name: ClassVar[str] = "ros2"

    def step(self, lin: Linearisation, rates, h) -> Increment:
        gh = _ROS2_GAMMA * h
        k1 = lin.solve(gh, lin.f0)
        f_star, w_star, drag_star = rates(h * k1)  # at y* = y0 + hk₁
        k2 = lin.solve(gh, f_star - 2 * k1)
        delta = h * (1.5 * k1 + 0.5 * k2)
        wa, wb = lin.forces_along(lin.w0, gh * k1), lin.forces_along(w_star, gh * k2)
        applied = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), wa, wb)
        drag = 0.5 * (lin.drag0 + drag_star + lin.ddrag * gh * (k1[0] + k2[0]))
        return Increment(delta=delta, applied=applied, drag=drag)


INTEGRATORS = {"ros2": Ros2, "euler": LinearlyImplicitEuler}
"""Integrator classes by their configuration name (`integrator_from` maps a name)."""


def integrator_from(value: Integrator | str, what: str = "integrator") -> Integrator:
    """An `Integrator` instance from an instance or a configuration name ("ros2", "euler")."""
    if isinstance(value, Integrator):
        return value
    if isinstance(value, str) and value in INTEGRATORS:
        return INTEGRATORS[value]()
    raise UserError(f"{what} must be one of {tuple(INTEGRATORS)} or an Integrator, got {value!r}")
