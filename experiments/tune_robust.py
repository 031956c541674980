"""Robust against nominal tuning (issue 10).

Scenario variants are sampled (NumPy, seeded) over road friction `car.mu_road`, mass
`car.mass`, CoG height `car.h_cg` and tire grip `car.tire.lambda_mux = lambda_muy`; every run
of the robust study has PER's 22 ms sensor-to-motor delay and sensor noise (speed 0.05 m/s,
yaw rate 0.005 rad/s, wheel speed 0.1 rad/s, acceleration 0.2 m/s²). The robust job trains on
sampled variants with loss = mean + CVaR_0.1 (`tune.cvar_weight = 1`); the nominal job trains
on the nominal car without noise or delay. Both tuned controllers (and the baseline) are then
validated with the EXACT allocator on an independently drawn held-out set (other seed) with
the delay and the noise, and compared on the mean of its worst 10 % scenario objectives.

    python3 experiments/tune_robust.py --out runs/robust
    python3 experiments/tune_robust.py --out /tmp/robust --smoke
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
import tomllib

import numpy as np

RANGES = {"mu_road": (0.55, 1.0), "mass": (280.0, 330.0), "h_cg": (0.26, 0.33),
          "tire": (0.85, 1.1)}
NOISE = [0.05, 0.005, 0.1, 0.2]
DELAY = 0.022


def _samples(base_tables, n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = copy.deepcopy(base_tables[i % len(base_tables)])
        t = {k: v for k, v in t.items() if not k.startswith("car")}
        t["name"] = f"{t.get('name', t['kind'])}_s{seed}_{i}"
        for key in ("speed",):
            if isinstance(t.get(key), list):
                t[key] = float(rng.choice(t[key]))
        mu, m, h, s = (float(rng.uniform(*RANGES[k])) for k in ("mu_road", "mass", "h_cg",
                                                                 "tire"))
        t["car"] = {"mu_road": round(mu, 3), "mass": round(m, 1), "h_cg": round(h, 3),
                    "tire": {"lambda_mux": round(s, 3), "lambda_muy": round(s, 3)}}
        out.append(t)
    return out


def main(argv=None) -> int:
    from tvsjax import config, tune
    from tvsjax._io import write_json
    from tvsjax.tuning.validate import validate_exact

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/robust")
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--n-train", type=int, default=12)
    p.add_argument("--n-heldout", type=int, default=20)
    a = p.parse_args(argv)
    if a.smoke:
        sys.path.insert(0, os.path.dirname(__file__))
        from tune_ablation import SMOKE

        base = tomllib.loads(SMOKE)
        n_train, n_held = 2, 3
    else:
        base = tomllib.loads(tune.DEFAULT_TOML)
        n_train, n_held = a.n_train, a.n_heldout
    held_tables = _samples(base["train"] + base["heldout"], n_held, seed=1001)

    def job(robust):
        doc = copy.deepcopy(base)
        if robust:
            doc["train"] = _samples(base["train"], n_train, seed=7)
            doc["simulation"] = {**doc.get("simulation", {}), "delay": DELAY, "noise": NOISE}
            doc["tune"]["cvar_weight"] = 1.0
            doc["tune"]["batch_size"] = min(max(doc["tune"].get("batch_size", 2), 3), n_train)
            doc["heldout"] = held_tables
        return tune.parse_spec(doc, source="robust job" if robust else "nominal job")

    spec_r = job(True)
    spec_n = job(False)
    # the common held-out set: independent samples, with delay and noise
    hdoc = {"simulation": dict(spec_r.document["train"]["simulation"]),
            "controller": base.get("controller", {}), "scenario": held_tables}
    held = config.build_job(config.parse_config(hdoc, source="held-out samples"))
    rows = {}
    for label, spec in (("nominal", spec_n), ("robust", spec_r)):
        res = tune.run(spec, os.path.join(a.out, label), progress=False, validate=False)
        tabs = validate_exact(spec, {"heldout": held}, res.theta, held.sim_config)
        for who in ("baseline", "tuned"):
            obj = np.asarray(tabs[f"{who}/exact/heldout"]["objective"])
            k = max(1, math.ceil(0.1 * obj.size))
            rows.setdefault(who if who == "baseline" else f"{label}-tuned", {
                "heldout_mean": float(obj.mean()),
                "heldout_worst10_mean": float(np.sort(obj)[::-1][:k].mean()),
                "n": int(obj.size)})
    for k, v in rows.items():
        print(f"{k:15s} held-out mean {v['heldout_mean']:.4f}  worst 10 % "
              f"{v['heldout_worst10_mean']:.4f}  (n = {v['n']})", flush=True)
    os.makedirs(a.out, exist_ok=True)
    write_json(os.path.join(a.out, "summary.json"), {"smoke": a.smoke, "rows": rows,
                                                      "ranges": RANGES, "noise": NOISE,
                                                      "delay_s": DELAY})
    return 0


if __name__ == "__main__":
    sys.exit(main())
