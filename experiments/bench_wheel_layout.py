"""Benchmark: the plant's per-wheel tire work on a batch of cars, in three memory layouts.

The closed loop batches single-vehicle functions with `jax.vmap`, so each per-wheel value of
the plant is a (batch, 4) array, and XLA:CPU stores it car-major (the 4 wheels of a car
adjacent). The fusions that read such arrays next to per-car values (broadcast along the
wheels) are emitted as two nested loops, cars outside and the 4 wheels inside, and LLVM
vectorises at most 4 wheels of one car at a time, or leaves the loop scalar (docs/timings.md,
sessions 29 and 30). This script measures what that layout costs on the plant's heaviest
per-wheel work, the tire as `tvsjax.dynamics.linearise` uses it in every substep: the load
fits (`tire.load_fits`), the forces at (tan α, S) (`tire.forces_at_tan`) and their two
forward-mode tangents, repeated `--iterations` times in a `lax.fori_loop` (the substeps).
The same single-vehicle function runs

- `vmap`: batched with `jax.vmap` over the cars, (batch, 4) arrays, as the closed loop runs it;
- `wheel-major`: called directly on (4, batch) arrays (per-wheel values (4, batch), per-car
  values (batch,): the function broadcasts over a trailing batch axis), so the cars of one
  wheel are adjacent and every fused loop runs along the batch;
- `constrained`: called directly on (batch, 4) arrays that `jax.experimental.layout.
  with_layout_constraint` stores wheel-major.

The three compute the same operations on the same values; only the memory order differs,
and the script reports the largest difference of their results (0 on the development VM).
Times are the best and the median of `--repeats` calls of the compiled loop on one CPU
device, alternated between the layouts in each round.

    python experiments/bench_wheel_layout.py [--batches 128 1024 4096] [--iterations 100]
        [--repeats 7] [--smoke] [--out runs/bench_wheel_layout]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time


def _tire_work(tp):
    """The per-wheel tire work of one substep's linearisation, for the tire parameters `tp`:
    f(fz, tan α, S, μ) -> F_x + F_y + 1e-6·(the four tangent entries) [N], shaped like fz."""
    import jax
    import jax.numpy as jnp

    from tvsjax import tire

    def work(fz, tan_a, slip, mu):
        fits = tire.load_fits(tp, fz, mu)
        (fx, fy), lin = jax.linearize(lambda t, s: tire.forces_at_tan(fits, t, s), tan_a, slip)
        one, zero = jnp.ones_like(tan_a), jnp.zeros_like(tan_a)
        fx_a, fy_a = lin(one, zero)  # per unit tan α
        fx_s, fy_s = lin(zero, one)  # per unit slip
        return fx + fy + 1e-6 * (fx_a + fy_a + fx_s + fy_s)

    return work


def _loop(f, iterations):
    """The compiled loop: `iterations` evaluations, each feeding a tiny multiple of its result
    back into the slip ratio (so no evaluation can be hoisted out of the loop)."""
    import jax

    def run(fz, tan_a, slip, mu):
        return jax.lax.fori_loop(
            0, iterations, lambda i, s: s + 1e-9 * f(fz, tan_a, s, mu), slip
        )

    return jax.jit(run)


def bench(batch: int, iterations: int, repeats: int) -> dict:
    """Times and result differences of the three layouts at one batch size."""
    import jax
    import numpy as np
    from jax.experimental.layout import Layout, with_layout_constraint

    from tvsjax.dynamics import PlantParams

    work = _tire_work(PlantParams().tire)
    wheel_major = Layout(major_to_minor=(1, 0))  # of a (batch, 4) array: the batch minor

    def constrained(fz, tan_a, slip, mu):
        fz, tan_a, slip = (with_layout_constraint(a, wheel_major) for a in (fz, tan_a, slip))
        return with_layout_constraint(work(fz, tan_a, slip, mu[:, None]), wheel_major)

    rng = np.random.default_rng(0)
    fz = (600.0 + 200.0 * rng.random((batch, 4))).astype(np.float32)  # [N]
    tan_a = (0.1 * rng.standard_normal((batch, 4))).astype(np.float32)
    slip = (0.05 * rng.standard_normal((batch, 4))).astype(np.float32)
    mu = (0.6 + 0.1 * rng.random(batch)).astype(np.float32)
    car_major = tuple(jax.device_put(a) for a in (fz, tan_a, slip, mu))
    by_wheel = tuple(jax.device_put(a) for a in (fz.T, tan_a.T, slip.T, mu))
    variants = {
        "vmap": (_loop(jax.vmap(work), iterations), car_major, False),
        "wheel-major": (_loop(work, iterations), by_wheel, True),
        "constrained": (_loop(constrained, iterations), car_major, False),
    }
    results, compile_s = {}, {}
    for name, (fn, args, transposed) in variants.items():
        t0 = time.perf_counter()
        out = np.asarray(jax.block_until_ready(fn(*args)))
        compile_s[name] = time.perf_counter() - t0
        results[name] = out.T if transposed else out
    times = {name: [] for name in variants}
    for _ in range(repeats):  # alternated: a slow moment of the machine hits every layout
        for name, (fn, args, _t) in variants.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    ref = results["vmap"]
    rows = {
        name: {
            "best_s": min(ts),
            "median_s": statistics.median(ts),
            "first_call_s": compile_s[name],
            "vmap_best_over_this_best": min(times["vmap"]) / min(ts),
            "max_abs_difference_from_vmap": float(np.max(np.abs(results[name] - ref))),
        }
        for name, ts in times.items()
    }
    return {"batch": batch, "iterations": iterations, "repeats": repeats, "layouts": rows}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1024, 4096])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (the test suite runs this)")
    ap.add_argument("--out", default="runs/bench_wheel_layout")
    args = ap.parse_args(argv)
    if args.smoke:
        args.batches, args.iterations, args.repeats = [16], 3, 1
    if min(args.batches) < 1 or args.iterations < 1 or args.repeats < 1:
        print("bench_wheel_layout: --batches, --iterations and --repeats must be >= 1",
              file=sys.stderr)
        raise SystemExit(2)

    from tvsjax.cli.xla import apply_xla_cpu_defaults

    apply_xla_cpu_defaults()  # the tvsjax command's code generation (before JAX starts)
    import jax

    from tvsjax._io import write_json

    report = {
        "device": str(jax.devices()[0]),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "runs": [bench(b, args.iterations, args.repeats) for b in args.batches],
    }
    print("  batch  layout        best ms  median ms  vmap/this  max |diff| N")
    for run in report["runs"]:
        for name, r in run["layouts"].items():
            print(f"  {run['batch']:5d}  {name:12s} {1e3 * r['best_s']:8.2f} "
                  f"{1e3 * r['median_s']:10.2f} {r['vmap_best_over_this_best']:10.2f}  "
                  f"{r['max_abs_difference_from_vmap']:.3g}")
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "bench_wheel_layout.json"), report)
    return report


if __name__ == "__main__":
    main()
