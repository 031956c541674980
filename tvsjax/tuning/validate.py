"""Evaluation of whole scenario sets, and validation with the EXACT allocator (issue 5, 10).

Sets are evaluated in padded chunks of the training batch size through the compiled tuner step
(with `update = 0` and the hard clip), so no further compilation is needed; the exact
allocator (qpsolvers through a host callback) runs a forward-only simulation of the baseline
and of the tuned controller, both with the hard yaw clip: the controller as it runs on the car.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import devices as _devices
from tvsjax import simulate as _sim
from tvsjax.controller import Allocation
from tvsjax.tuning import objective as _obj
from tvsjax.tuning.step import apply_theta


def chunks(n, size):
    """Index chunks of exactly `size` (the last padded by repeating index 0) and weights."""
    out = []
    for s in range(0, n, size):
        idx = list(range(s, min(n, s + size)))
        wts = [1.0] * len(idx) + [0.0] * (size - len(idx))
        idx += [0] * (size - len(idx))
        out.append((np.asarray(idx), np.asarray(wts)))
    return out


def evaluate(step, theta, opt_state, scenarios, n, batch):
    """(objective, terms, KPIs, status) per scenario of a whole set (NumPy), hard clip."""
    objs, terms, kpis, statuses = [], [], [], []
    for idx, wts in chunks(n, batch):
        part = _devices.take_rows(scenarios, idx)
        _, _, _, aux, _ = step(theta, opt_state, part, jnp.asarray(wts), 0.0, False)
        keep = wts > 0
        objs.append(np.asarray(aux["objective"])[keep])
        terms.append({k: np.asarray(v)[keep] for k, v in aux["terms"].items()})
        kpis.append({k: np.asarray(v)[keep] for k, v in aux["kpis"].items()})
        statuses.append(np.asarray(aux["status"])[keep])
    cat = lambda ds: {k: np.concatenate([d[k] for d in ds]) for k in ds[0]}  # noqa: E731
    return np.concatenate(objs), cat(terms), cat(kpis), np.concatenate(statuses)


def table(names, obj, terms, kpis, status):
    """A result table (JSON-ready): per-scenario objective, terms, KPIs, status, and means."""
    return {
        "names": list(names),
        "objective": [float(x) for x in obj],
        "objective_mean": float(np.mean(obj)),
        "terms_mean": {k: float(np.mean(v)) for k, v in terms.items()},
        "terms": {k: [float(x) for x in v] for k, v in terms.items()},
        "status": [int(s) for s in status],
        "kpis": {k: [float(x) for x in v] for k, v in kpis.items()},
    }


@eqx.filter_jit
def _objective_set(scenarios, thetas, sim_config, objective):
    """Objective, terms, KPIs and status of a batch (forward only, hard clip), each scenario
    under its own θ (`thetas`: one row per scenario)."""
    w = dict(objective)

    def one(s, theta):
        cp = apply_theta(s.controller, theta)
        cp = eqx.tree_at(lambda c: c.yaw_sharpness, cp, jnp.zeros(()))
        res = _sim.simulate(eqx.tree_at(lambda q: q.controller, s, cp), sim_config)
        total, terms = _obj.scenario_objective(res, s, w)
        return total, terms, res.kpis, res.status

    return jax.vmap(one)(scenarios, thetas)


def _stack(trees):
    """The batches `trees` as one (NumPy leaves), or None where their leaves differ in
    structure, dtype or trailing shape."""
    if len({jax.tree.structure(t) for t in trees}) != 1:
        return None
    leaves = [jax.tree.leaves(t) for t in trees]
    out = []
    for parts in zip(*leaves, strict=True):
        parts = [np.asarray(p) for p in parts]
        if len({(p.shape[1:], p.dtype) for p in parts}) != 1:
            return None
        out.append(np.concatenate(parts))
    return jax.tree.unflatten(jax.tree.structure(trees[0]), out)


def validate_exact(spec, sets, best_theta, sim_config):
    """Tables `{baseline,tuned}/exact/{train,heldout}` under the exact allocator.
    `sets`: {"train": job, "heldout": job} (`config.Job`).

    Every table comes from one compiled program where the sets' scenarios stack (the same
    leaves and trailing shapes, as where one tuner step program evaluates both sets): both
    sets under both controllers in one batch. The exact allocator's host callbacks keep XLA's
    executable out of JAX's persistent cache, so each distinct program compiles in every job,
    warm or cold."""
    cfg = dataclasses.replace(sim_config, allocation=Allocation.EXACT)
    objective = tuple(sorted(spec.objective.items()))
    zero = {k: np.zeros(np.shape(v), np.asarray(v).dtype) for k, v in best_theta.items()}
    runs = [(label, th, part, job) for label, th in (("baseline", zero), ("tuned", best_theta))
            for part, job in sets.items()]
    rows = [{k: np.broadcast_to(np.asarray(v), (len(job.names),) + np.shape(v))
             for k, v in th.items()} for _, th, _, job in runs]
    batch = _stack([job.scenarios for *_, job in runs])
    if batch is not None:  # the θ rows stack always: `zero` has `best_theta`'s leaves
        results = jax.tree.map(np.asarray, _objective_set(batch, _stack(rows), cfg, objective))
        sizes = np.array([len(job.names) for *_, job in runs])
        ends = np.cumsum(sizes)
        parts = [jax.tree.map(lambda a, s=s, e=e: a[s:e], results)
                 for s, e in zip(ends - sizes, ends, strict=True)]
    else:  # one program per set
        parts = [jax.tree.map(np.asarray, _objective_set(job.scenarios, row, cfg, objective))
                 for (*_, job), row in zip(runs, rows, strict=True)]
    out = {}
    for (label, _, part, job), (obj, terms, kp, st) in zip(runs, parts, strict=True):
        out[f"{label}/exact/{part}"] = table(job.names, obj, terms, kp, st)
    return out


def term_improvement(tables, alloc="exact", part="heldout"):
    """Per objective term: baseline mean, tuned mean and the change (tuned − baseline)."""
    b = tables[f"baseline/{alloc}/{part}"]["terms_mean"]
    t = tables[f"tuned/{alloc}/{part}"]["terms_mean"]
    return {k: {"baseline": b[k], "tuned": t[k], "change": t[k] - b[k]} for k in b}
