"""tvsjax: a JAX-differentiable, batched simulator and tuner for the PER22 torque vectoring
controller (see `TVS_SPEC.md` in the project's shared spec for every equation and constant).

The data flow reads from the module names:

    steering -> kinematics -> tire -> controller -> allocator -> dynamics -> simulate -> kpis

with `manoeuvres` and `driver` feeding the closed loop, `ttc` / `synthetic` / `tirefit` for
tire data, `tune` and `export` for tuning the controller and writing its configuration, and
`sweep` for sensitivity studies. The names below are the public API; everything else is
reachable through its module. Importing tvsjax never changes global JAX state (no x64, no
XLA flags).
"""

from tvsjax import (
    allocator,
    batch,
    config,
    controller,
    driver,
    dynamics,
    export,
    kinematics,
    kpis,
    manoeuvres,
    params,
    rundir,
    schema,
    simulate,
    steering,
    sweep,
    tire,
    tune,
)
from tvsjax._errors import UserError
from tvsjax._version import __version__
from tvsjax.allocator import AllocatorConfig, AllocStatus, build_problem, solve, solve_exact
from tvsjax.controller import Allocation, ControllerParams
from tvsjax.dynamics import PlantParams, PlantState
from tvsjax.kinematics import Geometry
from tvsjax.simulate import Scenario, SimConfig, Status, simulate_batch
from tvsjax.steering import SteeringParams
from tvsjax.tire import TireParams, fx_max, load_params, save_params, tire_forces
from tvsjax.tiredata import fit as tirefit
from tvsjax.tiredata import synthetic, ttc
from tvsjax.tiredata.fit import fit_tire
from tvsjax.tiredata.ttc import TireData, load_runs

__all__ = [
    "Allocation",
    "AllocStatus",
    "AllocatorConfig",
    "ControllerParams",
    "Geometry",
    "PlantParams",
    "PlantState",
    "Scenario",
    "SimConfig",
    "Status",
    "SteeringParams",
    "TireData",
    "TireParams",
    "UserError",
    "__version__",
    "allocator",
    "batch",
    "build_problem",
    "config",
    "controller",
    "driver",
    "dynamics",
    "export",
    "fit_tire",
    "fx_max",
    "kinematics",
    "kpis",
    "load_params",
    "load_runs",
    "manoeuvres",
    "params",
    "rundir",
    "save_params",
    "schema",
    "simulate",
    "simulate_batch",
    "solve",
    "solve_exact",
    "steering",
    "sweep",
    "synthetic",
    "tire",
    "tirefit",
    "tire_forces",
    "ttc",
    "tune",
]
