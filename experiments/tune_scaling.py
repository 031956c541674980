"""Time per tuning step and peak memory of the loss-and-gradient step, by problem size.

Each size runs in its own subprocess (so the peak resident memory is that size's alone): it
builds B scenarios of a T-second constant-velocity turn mix, compiles the tuner's
loss-and-gradient function (`tvsjax.tune.make_loss`, reverse mode through the checkpointed
closed loop), then times one more step. Reported: compile+first step, step time (median of
`--repeats`), peak RSS, and whether any gradient was non-finite.

    python experiments/tune_scaling.py --out runs/tune_scaling --sizes 4x4 1024x10
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

CHILD = r"""
import json, resource, statistics, sys, time
import jax, jax.numpy as jnp, numpy as np
from tvsjax import manoeuvres as man, simulate as sim, tune
B, T, R = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
base = [sim.Scenario.default(man.constant_velocity_turn(v, 60.0, t_ramp=0.5, duration=T))
        for v in (8.0, 10.0, 12.0, 14.0, 16.0)]
idx = np.arange(B) % len(base)
sc = jax.tree.map(lambda a: a[idx], sim.stack_scenarios(base))
spec = tune.default_spec()
f = tune.make_loss(spec, sim.SimConfig(duration=T))
cp0 = jax.tree.map(lambda a: a[0], sc.controller)
theta = tune.init_theta(spec.names, cp0)
w = jnp.ones(B)
t0 = time.perf_counter()
out = f(theta, sc, w); jax.block_until_ready(out)
first = time.perf_counter() - t0
times = []
for _ in range(R):
    t0 = time.perf_counter(); out = f(theta, sc, w); jax.block_until_ready(out)
    times.append(time.perf_counter() - t0)
(loss, aux), g = out
finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
print(json.dumps({"batch": B, "duration_s": T, "compile_and_first_s": first,
                  "step_s_median": statistics.median(times), "loss": float(loss),
                  "grad_finite": finite,
                  "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "backend": jax.default_backend()}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/tune_scaling")
    ap.add_argument(
        "--sizes",
        nargs="+",
        default=["4x4", "1024x10"],
        help="BATCHxSECONDS entries (default: the default job's minibatch, 1024x10)",
    )
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    rows = []
    for size in args.sizes:
        b, t = size.lower().split("x")
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, b, t, str(args.repeats)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            rows.append({"size": size, "error": proc.stderr[-2000:]})
            print(f"{size}: FAILED\n{proc.stderr[-2000:]}")
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(
            f"{size}: compile+first {row['compile_and_first_s']:.1f} s, step "
            f"{row['step_s_median']:.2f} s, peak RSS {row['peak_rss_MiB']:.0f} MiB, "
            f"grad finite {row['grad_finite']}"
        )
    from tvsjax._io import write_json

    os.makedirs(args.out, exist_ok=True)
    write_json(
        os.path.join(args.out, "tune_scaling.json"),
        {"rows": rows, "cpu_count": os.cpu_count(), "platform": platform.platform()},
    )
    return rows


if __name__ == "__main__":
    main()
