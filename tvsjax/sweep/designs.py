"""Designs: points in the unit cube mapped to the parameter ranges (grid, random, LHS, scrambled
Sobol).
"""

from __future__ import annotations

import math

import numpy as np

from tvsjax.sweep.spec import SweepSpec

# --- designs -------------------------------------------------------------------------------------


def design_unit(spec: SweepSpec) -> np.ndarray:
    """The design in the unit cube, shape (n, d), float64 (deterministic given the spec)."""
    d = len(spec.parameters)
    if spec.design == "grid":
        axes = [np.linspace(0.0, 1.0, p.points) for p in spec.parameters]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.reshape(-1) for m in mesh], axis=1)
    if spec.design == "random":
        return np.random.default_rng(spec.seed).random((spec.n, d))
    from scipy.stats import qmc

    if spec.design == "lhs":
        return qmc.LatinHypercube(d, rng=spec.seed).random(spec.n)
    sob = qmc.Sobol(d, scramble=True, rng=spec.seed)
    return sob.random_base2(int(round(math.log2(spec.n))))


def design_values(spec: SweepSpec) -> np.ndarray:
    """The design in parameter units, shape (n, d), float64; column j is `spec.names[j]`."""
    u = design_unit(spec)
    return np.stack([p.from_unit(u[:, j]) for j, p in enumerate(spec.parameters)], axis=1)
