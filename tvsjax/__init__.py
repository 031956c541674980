"""tvsjax: a JAX-differentiable, batched simulator and tuner for the PER22 torque vectoring
controller (see `TVS_SPEC.md` in the project's shared spec for every equation and constant).

The public API is re-exported here; implementation lives in one module per concept:

    steering -> kinematics -> tire -> controller -> allocator -> dynamics -> simulate

Importing tvsjax never changes global JAX state (no x64, no XLA flags).
"""

from tvsjax._errors import UserError

__version__ = "0.1.0"

__all__ = ["UserError", "__version__"]
