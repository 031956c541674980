"""Autodiff sensitivities: the Jacobian of the KPIs with respect to the parameters at one design
point, elasticities, ranked tables.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax import config as _config
from tvsjax import params as _params
from tvsjax._errors import UserError
from tvsjax._io import atomic_write, write_json
from tvsjax.kpis import KPI_NAMES, KPI_UNITS
from tvsjax.sweep.plots import figure_name, plot_tornado
from tvsjax.sweep.runner import apply_values, float64_mode
from tvsjax.sweep.spec import SweepSpec
from tvsjax.sweep.table import format_cell, status_flags

# --- autodiff sensitivities ----------------------------------------------------------------------


@dataclasses.dataclass
class Sensitivities:
    """Local sensitivities at one point: `values` (p,) of `names`, `kpi_values` (K,) of
    `kpis`, `jacobian` (K, p) = ∂KPI/∂param in KPI units per parameter unit, `elasticity`
    (K, p) = jacobian · p / KPI (NaN where |KPI| <= `kpi_tol`), `mode` ("jacfwd" | "jacrev"),
    `status` (int `Status` flags of the run at the point)."""

    names: list[str]
    kpis: list[str]
    values: np.ndarray
    kpi_values: np.ndarray
    jacobian: np.ndarray
    elasticity: np.ndarray
    mode: str
    status: int
    kpi_tol: float

    def ranked(self) -> list[dict[str, Any]]:
        """Rows (kpi, rank, parameter, value, kpi_value, derivative, elasticity), ranked per KPI
        by |elasticity| (undefined elasticities last, then by |derivative · value|)."""
        rows = []
        for k, kpi in enumerate(self.kpis):
            e = self.elasticity[k]
            key = [
                (
                    -abs(e[j]) if np.isfinite(e[j]) else math.inf,
                    -abs(self.jacobian[k, j] * self.values[j]),
                )
                for j in range(len(self.names))
            ]
            order = sorted(range(len(self.names)), key=lambda j: key[j])
            for rank, j in enumerate(order, 1):
                rows.append(
                    {
                        "kpi": kpi,
                        "kpi_unit": KPI_UNITS[kpi],
                        "rank": rank,
                        "parameter": self.names[j],
                        "value": float(self.values[j]),
                        "kpi_value": float(self.kpi_values[k]),
                        "derivative": float(self.jacobian[k, j]),
                        "elasticity": float(e[j]) if np.isfinite(e[j]) else None,
                    }
                )
        return rows


def _scalar_value(scenario, name: str) -> float:
    v = np.asarray(_params.get(scenario, name), dtype=float)
    if v.ndim and not np.all(v == v.reshape(-1)[0]):
        raise UserError(
            f"parameter {name!r} has different values per element {v.tolist()}; name one "
            f"element ({name}[0], ...)"
        )
    return float(v.reshape(-1)[0])


def jacobian_mode(n_params: int, n_kpis: int) -> str:
    """ "jacfwd" when n_params <= n_kpis (one forward-mode JVP per parameter, vmapped, and no
    stored trajectory), else "jacrev" (one reverse-mode VJP per KPI, residuals checkpointed
    per controller period)."""
    return "jacfwd" if n_params <= n_kpis else "jacrev"


def sensitivities(
    base,
    names: Sequence[str],
    sim_config=None,
    kpis: Sequence[str] | None = None,
    *,
    values: Sequence[float] | None = None,
    mode: str = "auto",
    kpi_tol: float = 1e-6,
) -> Sensitivities:
    """Jacobian of the KPIs w.r.t. the named parameters of ONE `Scenario` `base`, in one
    compiled call (see `jacobian_mode`), with normalised elasticities.

    `values`: the design point (default: the base scenario's values; a per-wheel leaf must
    then have equal elements). Units: the parameters' and KPIs' own (`KPI_UNITS`). Run under
    `jax.enable_x64(True)` (and build `base` there) for derivatives accurate to ~1e-8.
    `sim_config` gets `surface_patches` False where the design point uses no road patch
    (`simulate.patches_off_if_unused`: the same values; it saved ~16 % of the tuner's reverse
    mode, docs/timings.md, session 22, and was not timed here).
    """
    import jax
    import jax.numpy as jnp

    from tvsjax.simulate import SimConfig, patches_off_if_unused, simulate

    names = list(names)
    kpis = list(KPI_NAMES if kpis is None else kpis)
    for k in kpis:
        if k not in KPI_NAMES:
            raise UserError(f"unknown KPI {k!r}; known: {', '.join(KPI_NAMES)}")
    if not names:
        raise UserError("sensitivities: no parameters")
    sim_config = SimConfig() if sim_config is None else sim_config
    if values is None:
        values = [_scalar_value(base, n) for n in names]
    point = base
    for n, v in zip(names, values, strict=True):
        point = _params.set(point, n, float(v))  # eager check: name, shape, finiteness
    # no road patch coverage where the design point uses none (strict inequalities, so it
    # uses none nearby either and the derivatives are the same; SimConfig.surface_patches)
    sim_config = patches_off_if_unused(sim_config, point)
    if mode == "auto":
        mode = jacobian_mode(len(names), len(kpis))
    if mode not in ("jacfwd", "jacrev"):
        raise UserError(f"mode = {mode!r}: choose 'auto', 'jacfwd' or 'jacrev'")

    def f(theta, scen):
        res = simulate(apply_values(scen, names, theta), sim_config)
        y = jnp.stack([res.kpis[k] for k in kpis])
        return y, (y, res.status)

    jac = (jax.jacfwd if mode == "jacfwd" else jax.jacrev)(f, has_aux=True)
    theta = jnp.asarray(values, dtype=jnp.result_type(float))
    J, (y, status) = jax.device_get(jax.jit(jac)(theta, base))
    J = np.asarray(J, dtype=float)
    y = np.asarray(y, dtype=float)
    p = np.asarray(values, dtype=float)
    defined = np.abs(y) > kpi_tol
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(defined[:, None], J * p[None, :] / np.where(defined, y, 1.0)[:, None], np.nan)
    return Sensitivities(
        names=names,
        kpis=kpis,
        values=p,
        kpi_values=y,
        jacobian=J,
        elasticity=e,
        mode=mode,
        status=int(status),
        kpi_tol=kpi_tol,
    )


def spec_sensitivities(spec: SweepSpec, at: str = "base", **kw) -> Sensitivities:
    """`sensitivities` of a sweep spec's base run w.r.t. its parameters, at the base values
    (`at="base"`) or at the centre of the ranges (`at="center"`; geometric for log scales)."""
    with float64_mode(spec.job.simulation.x64):
        job = _config.build_job(spec.job)
        import jax

        base = jax.tree.map(lambda a: a[0], job.scenarios)
        if at == "base":
            values = None
        elif at == "center":
            values = [float(p.from_unit(np.asarray(0.5))) for p in spec.parameters]
        else:
            raise UserError(f"sensitivity point {at!r}: choose 'base' or 'center'")
        return sensitivities(base, spec.names, job.sim_config, spec.kpis, values=values, **kw)


def write_sensitivities(
    sens: Sensitivities, out: str | os.PathLike, meta: Mapping[str, Any] | None = None
) -> list[str]:
    """Write `sensitivities.json`, `sensitivities.csv` (the ranked table) and
    `figures/tornado_<kpi>.png` into `out`; returns the file names."""
    out = Path(out)
    rows = sens.ranked()
    files = ["sensitivities.json", "sensitivities.csv"]
    write_json(
        out / "sensitivities.json",
        {
            **(dict(meta) if meta else {}),
            "mode": sens.mode,
            "mode_rule": "jacfwd when #parameters <= #KPIs, else jacrev",
            "status": {"code": sens.status, "flags": status_flags(sens.status)},
            "kpi_tol": sens.kpi_tol,
            "point": dict(zip(sens.names, map(float, sens.values), strict=True)),
            "kpi_values": {k: float(v) for k, v in zip(sens.kpis, sens.kpi_values, strict=True)},
            "ranked": rows,
        },
    )
    with atomic_write(out / "sensitivities.csv", "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        keys = list(rows[0])
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r[k] is None else format_cell(r[k]) for k in keys])
    for kpi in sens.kpis:
        f = f"figures/tornado_{figure_name(kpi)}.png"
        plot_tornado(sens, kpi, out / f)
        files.append(f)
    return files
