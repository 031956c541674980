"""Vehicle-behaviour criteria from logged or simulated runs (seed 001, steering-robot tests).

- `channels`: the `Log` of one run (the simulated traces' channel names), CSV / run-directory
  loading with validation, padding for batches.
- `metrics`: the criteria as pure, batchable JAX functions on channels.
- `evaluate`: which criteria each test procedure yields (`KIND_CRITERIA`) and their evaluation
  on a `Log` (`criteria_of` pure, `evaluate` eager with input checks).
- `human`: the stochastic human driver beside the deterministic robot input.
- `repeatability`: N repeated runs per driver and variant, spreads and separation verdicts.
- `report`: criteria tables (JSON/CSV with units) and figures.
"""

from tvsjax.criteria.channels import Log, from_trace, load_csv, load_run_dir, pad
from tvsjax.criteria.evaluate import CRITERIA, KIND_CRITERIA, Car, criteria_of, evaluate

__all__ = [
    "CRITERIA",
    "KIND_CRITERIA",
    "Car",
    "Log",
    "criteria_of",
    "evaluate",
    "from_trace",
    "load_csv",
    "load_run_dir",
    "pad",
]
