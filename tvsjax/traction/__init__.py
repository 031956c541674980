"""Traction control of seed 002 (traction control concepts): slip-ratio and vehicle-speed
estimation (`estimation`) and the SRC, SMC, MFC and MTTE controllers (`controllers`), each a
pure one-vehicle step returning a per-wheel drive-torque cap. The slip-minimisation allocator
is `tvsjax.allocation.slipmin`."""

from tvsjax.traction.controllers import (
    MODES,
    MFCParams,
    MTTEParams,
    SMCParams,
    SRCParams,
    TractionInput,
    TractionMode,
    TractionOutput,
    TractionParams,
    TractionState,
    traction_step,
)
from tvsjax.traction.estimation import (
    SpeedEstimatorParams,
    estimate_speed,
    slip_ratio,
    wheel_hub_speeds,
)

__all__ = [
    "MODES",
    "MFCParams",
    "MTTEParams",
    "SMCParams",
    "SRCParams",
    "SpeedEstimatorParams",
    "TractionInput",
    "TractionMode",
    "TractionOutput",
    "TractionParams",
    "TractionState",
    "estimate_speed",
    "slip_ratio",
    "traction_step",
    "wheel_hub_speeds",
]
