"""Ablation of what the tuner tunes (issue 10): gains only / + yaw limit / + K_u / + controller
tire (tire-estimate scales and tire-fit coefficients), each tuned on the same job and validated
with the EXACT allocator on the held-out set; prints the held-out objective and its terms.

    python3 experiments/tune_ablation.py --out runs/ablation            # the default job
    python3 experiments/tune_ablation.py --out /tmp/ablation --smoke    # tiny job, 2 steps

Writes `summary.json` (one row per variant: tuned groups, steps, seconds, held-out objective
under the exact allocator for baseline and tuned, the tuned held-out terms) into --out.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
import tomllib

VARIANTS = (
    ("gains", ("gains",)),
    ("+ yaw limit", ("gains", "yaw_spline")),
    ("+ K_u", ("gains", "yaw_spline", "ku")),
    ("+ controller tire", ("gains", "yaw_spline", "ku", "tire_scale", "controller_tire")),
)

SMOKE = """
[tune]
steps = 2
batch_size = 2
eval_every = 1
seed = 1
[simulation]
duration = 1.0
[controller]
preset = "tvsjax"
[[train]]
kind = "constant_velocity_turn"
speed = [10.0, 14.0]
steer_deg = 120.0
t_ramp = 0.2
duration = 1.0
[[heldout]]
kind = "step_steer"
speed = 13.0
steer_deg = 90.0
t_step = 0.2
duration = 1.0
"""


def job_document(smoke: bool) -> dict:
    from tvsjax import tune

    return tomllib.loads(SMOKE if smoke else tune.DEFAULT_TOML)


def main(argv=None) -> int:
    from tvsjax import tune
    from tvsjax._io import write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--smoke", action="store_true")
    a = p.parse_args(argv)
    base = job_document(a.smoke)
    rows = []
    for label, groups in VARIANTS:
        doc = copy.deepcopy(base)
        doc.setdefault("tune", {})["params"] = {g: g in groups for g in tune.GROUPS}
        spec = tune.parse_spec(doc, source=f"ablation {label}")
        out = os.path.join(a.out, label.replace("+ ", "plus_").replace(" ", "_"))
        t0 = time.perf_counter()
        res = tune.run(spec, out, progress=False, validate=True)
        s = res.summary
        tab_b, tab_t = s["tables"]["baseline/exact/heldout"], s["tables"]["tuned/exact/heldout"]
        rows.append({"variant": label, "groups": list(groups), "steps": s["steps_run"],
                     "seconds": time.perf_counter() - t0,
                     "heldout_exact_baseline": tab_b["objective_mean"],
                     "heldout_exact_tuned": tab_t["objective_mean"],
                     "heldout_terms_tuned": tab_t["terms_mean"],
                     "heldout_terms_baseline": tab_b["terms_mean"]})
        print(f"{label:20s} held-out (exact): {tab_b['objective_mean']:.4f} -> "
              f"{tab_t['objective_mean']:.4f}  terms: "
              + ", ".join(f"{k}={v:.3f}" for k, v in tab_t["terms_mean"].items()), flush=True)
    os.makedirs(a.out, exist_ok=True)
    write_json(os.path.join(a.out, "summary.json"), {"smoke": a.smoke, "rows": rows})
    json.dump({"rows": [{k: r[k] for k in ("variant", "heldout_exact_tuned")} for r in rows]},
              sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
