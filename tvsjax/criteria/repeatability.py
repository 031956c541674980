"""Driver-vs-robot repeatability (seed 001 5.7): which criteria separate two car variants?

For every procedure, every car variant and every driver (`human.DriverErrors`), `n_repeat`
runs are simulated in ONE batch (independent driver errors per run, `human.perturb`), each
trace becomes a log with sensor noise (`channels.add_sensor_noise`), and the procedure's
criteria are computed batched (`evaluate.criteria_of` under vmap; event times detected
from the logged signals, as in a real test). Per criterion and driver:
mean and standard deviation per variant, the spread relative to the variant difference, and
Welch's t-test between the two variants; a criterion "separates" the variants with a driver
when p < `alpha` (0.05 by default, two-sided). The verdict per criterion: "both", "robot only",
"human only" or "neither".
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import jax
import numpy as np

from tvsjax.criteria import channels as ch
from tvsjax.criteria import human
from tvsjax.criteria.evaluate import Car, criteria_of

HEADLINE = {
    "ramp_steer": [
        ("cornering_stiffness", "C_front"),
        ("cornering_stiffness", "C_rear"),
        ("understeer_gradient", "K_deg_per_g"),
        ("slip_curve_front", "F_peak"),
    ],
    "step_steer": [
        ("step_response", "gain"),
        ("step_response", "T_90"),
        ("step_response", "overshoot"),
        ("responsiveness", "responsiveness"),
    ],
    "sine_step": [
        ("step_response", "gain"),
        ("step_response", "T_peak"),
        ("cornering_stiffness", "C_front"),
    ],
    "impulse_steer": [("responsiveness", "responsiveness")],
    "braking": [("friction", "mu")],
    "constant_radius": [
        ("understeer_constant_radius", "K_deg_per_g"),
        ("cornering_stiffness", "C_front"),
    ],
}
"""The criteria reported per procedure kind (criterion, key)."""


def study(
    procedures: Sequence[tuple[str, str, dict]],
    variants: Mapping[str, object],
    drivers: Mapping[str, human.DriverErrors],
    n_repeat: int,
    *,
    seed: int = 0,
    alpha: float = 0.05,
    sim_config=None,
    progress=print,
) -> dict:
    """Run the study. `procedures`: (name, manoeuvre kind, builder args); `variants`: name ->
    `PlantParams` (exactly two); `drivers`: name -> errors (e.g. {"robot": ..., "human": ...}).
    Returns {"procedures": {name: {"criteria": {"crit.key": {driver: {...}}}}}, "timing": ...}.
    """
    from scipy import stats

    from tvsjax import manoeuvres as man
    from tvsjax import simulate as sim
    from tvsjax.controller import ControllerParams
    from tvsjax.driver import DriverParams

    if len(variants) != 2:
        raise ValueError("the study compares exactly two variants")
    vnames, dnames = list(variants), list(drivers)
    key = jax.random.key(seed)
    ms, labels = [], []
    for pi, (pname, kind, args) in enumerate(procedures):
        base = man.from_spec(kind, **args)
        for vi, vname in enumerate(vnames):
            for di, dname in enumerate(dnames):
                k = jax.random.fold_in(key, (pi * 16 + vi) * 16 + di)
                rep = human.repeats(base, drivers[dname], k, n_repeat)
                for i in range(n_repeat):
                    ms.append(jax.tree.map(lambda a, i=i: a[i], rep))
                    labels.append((pname, kind, vname, dname, i))
    dur = max(float(m.duration) for m in ms)
    scs = sim.stack_scenarios(
        [
            sim.Scenario(
                plant=variants[lab[2]],
                controller=ControllerParams.per22(),
                driver=DriverParams.default(),
                manoeuvre=m,
                seed=jax.numpy.asarray(j, dtype=jax.numpy.uint32),
            )
            for j, (m, lab) in enumerate(zip(ms, labels, strict=True))
        ]
    )
    cfg = sim.SimConfig(duration=dur) if sim_config is None else sim_config
    cfg = sim.patches_off_if_unused(cfg, scs)  # the same values, a cheaper program
    progress(f"simulating {len(ms)} runs of {dur:.1f} s ...")
    t0 = time.perf_counter()
    res = jax.block_until_ready(sim.simulate_batch(scs, cfg))
    t_sim = time.perf_counter() - t0
    car = Car.from_plant()
    out: dict = {
        "procedures": {},
        "n_repeat": n_repeat,
        "variants": vnames,
        "drivers": dnames,
        "alpha": alpha,
    }
    status = np.asarray(res.status)
    for pname, kind, _ in procedures:
        idx = [j for j, lab in enumerate(labels) if lab[0] == pname]
        logs = []
        for j in idx:
            tr = jax.tree.map(lambda a, j=j: np.asarray(a[j]), res.trace)
            lg = ch.from_trace(tr, t_end=float(ms[j].duration))
            logs.append(ch.add_sensor_noise(lg, jax.random.fold_in(key, 100000 + j)))
        batch = ch.pad(logs)
        # event times are detected from the logged signals (steering or deceleration onset),
        # as in a real test: the human's onset differs from the nominal manoeuvre's
        vals = jax.jit(jax.vmap(lambda lg, kind=kind: criteria_of(lg, kind, car)))(batch)
        crit_out = {}
        for crit, keyname in HEADLINE.get(kind, []):
            x = np.asarray(vals[crit][keyname])
            per = {}
            for dname in dnames:
                groups = []
                for vname in vnames:
                    sel = [
                        n
                        for n, j in enumerate(idx)
                        if labels[j][2] == vname and labels[j][3] == dname
                    ]
                    groups.append(x[sel])
                a, b = groups
                diff = float(np.mean(b) - np.mean(a))
                if np.std(a) == 0 and np.std(b) == 0:
                    p = 0.0 if diff != 0 else 1.0
                else:
                    p = float(stats.ttest_ind(a, b, equal_var=False).pvalue)
                pooled = float(np.sqrt(0.5 * (np.var(a, ddof=1) + np.var(b, ddof=1))))
                per[dname] = {
                    "mean": [float(np.mean(g)) for g in groups],
                    "std": [float(np.std(g, ddof=1)) for g in groups],
                    "difference": diff,
                    "effect_size": abs(diff) / pooled if pooled > 0 else float("inf"),
                    "p_value": p,
                    "separates": bool(p < alpha),
                }
            sep = {d: per[d]["separates"] for d in dnames}
            verdict = _verdict(sep)
            crit_out[f"{crit}.{keyname}"] = {"drivers": per, "verdict": verdict}
        out["procedures"][pname] = {
            "kind": kind,
            "criteria": crit_out,
            "status_nonzero": int(np.sum(status[idx] != 0)),
        }
    out["timing"] = {
        "simulate_s": t_sim,
        "n_runs": len(ms),
        "duration_s": dur,
        "backend": jax.default_backend(),
    }
    return out


def _verdict(sep: Mapping[str, bool]) -> str:
    r, h = sep.get("robot", False), sep.get("human", False)
    return {
        (True, True): "both",
        (True, False): "robot only",
        (False, True): "human only",
        (False, False): "neither",
    }[(r, h)]
