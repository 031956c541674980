"""Benchmark: closed-loop car-steps per second of the batched simulator.

Reports, on this machine, for batches of B scenarios (default 1, 64, 1024, 4096) of a mixed
manoeuvre set (constant-velocity turns, step steer, skidpad, acceleration, braking):

- compile time (first call) and run time (median of repeats, `block_until_ready`) of
  `simulate_batch` with the differentiable allocator, as controller periods × scenarios per
  second ("car-steps/s"; each period is `PlantParams.n_substeps` plant substeps, so plant
  steps/s is that times larger); on one device and, where there are several, split over all
  of them (`tvsjax.devices`; the script creates one CPU device per core as the `tvsjax`
  command does, `--devices N` to choose); every batch and device count is compiled first and
  their repeats are alternated in one run (the best of the repeats is in the JSON too);
- (a) the whole closed loop in NumPy (`experiments/numpy_closed_loop.py`: driver, controller,
  the allocator's closed-form solver, plant), vectorised over scenarios, in the SAME dtype as
  the JAX run, and the ratio JAX / NumPy of car-steps/s measured in this run; and the NumPy
  plant alone (`experiments/numpy_plant.py`, open loop, same dtype) for reference;
- (b) the validation path: the same closed loop with the exact qpsolvers allocator called for
  each scenario and controller step through `jax.pure_callback` (`Allocation.EXACT`);
- the peak resident memory of the process.

    python experiments/bench_closed_loop.py --out runs/bench_closed_loop [--batches 1 64 1024 4096]
        [--duration 2.0] [--repeats 3] [--exact-batches 1 16] [--devices N]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import platform
import resource
import statistics
import time

import jax
import numpy as np

from tvsjax import manoeuvres as man
from tvsjax import simulate as sim
from tvsjax._io import write_json
from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults
from tvsjax.controller import Allocation
from tvsjax.devices import n_shards

HERE = pathlib.Path(__file__).resolve().parent


def scenario_batch(n: int, duration: float) -> sim.Scenario:
    kinds = [
        lambda i: man.constant_velocity_turn(
            6.0 + 19.0 * (i % 7) / 6, 60.0, t_ramp=0.5, duration=duration
        ),
        lambda i: man.step_steer(8.0 + (i % 5) * 3.0, 40.0, t_step=0.5, duration=duration),
        lambda i: man.skidpad(11.0, duration=duration),
        lambda i: man.acceleration(duration=duration),
        lambda i: man.braking(15.0 + (i % 4) * 3.0, t_brake=0.5, duration=duration),
    ]
    base = [sim.Scenario.default(kinds[i % len(kinds)](i)) for i in range(min(n, 35))]
    idx = np.arange(n) % len(base)
    stacked = sim.stack_scenarios(base)
    return jax.tree.map(lambda a: a[idx], stacked)


def bench_jax(batches, duration, repeats, allocation=Allocation.DIFFERENTIABLE, devices=(None,)):
    """`simulate_batch` at each batch, on each device count of `devices` (None = every local
    device; 1 = one). Every (batch, device count) is compiled first, then their repeats are
    alternated, so that machine drift hits them alike: the comparison across batches (is
    4096 at least as fast per car-step as 1024?) is then made at the same moments, not minutes
    apart (the development VM's speed wanders by 20-30 % over minutes, docs/timings.md)."""
    cfg = sim.SimConfig(duration=duration, allocation=allocation)
    out = []
    scen, calls, first, results = {}, {}, {}, {}
    for b in batches:
        scen[b] = sc = scenario_batch(b, duration)
        for d in devices:
            calls[b, d] = lambda sc=sc, d=d: sim.simulate_batch(sc, cfg, devices=d)
    for key, fn in calls.items():
        t0 = time.perf_counter()
        results[key] = jax.block_until_ready(fn())
        first[key] = time.perf_counter() - t0
    runs = {key: [] for key in calls}
    for _ in range(repeats):
        for key, fn in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            runs[key].append(time.perf_counter() - t0)
    for b in batches:
        sc = scen[b]
        n_periods = sim.n_periods(cfg, float(sc.controller.period))
        steps = b * n_periods
        for d in devices:
            res = results[b, d]
            run_s = statistics.median(runs[b, d])
            # the count simulate_batch uses (its own rule: batch 1 runs on one device)
            used = 1 if allocation == Allocation.EXACT else n_shards(b, exact=False)
            used = used if d is None else min(used, d)
            row = {
                "batch": b,
                "devices": used,
                "periods_per_scenario": n_periods,
                "compile_s": max(first[b, d] - run_s, 0.0),
                "run_s": run_s,
                "best_run_s": min(runs[b, d]),
                "car_steps_per_s": steps / run_s,
                "plant_steps_per_s": steps * int(sc.plant.n_substeps) / run_s,
                "numerical_failures": int(np.sum(np.asarray(res.status) & sim.Status.NUMERICAL)),
            }
            out.append(row)
            print(
                f"  {allocation.value:14s} B={b:5d} on {used:2d} device(s): compile"
                f" {row['compile_s']:6.1f} s, run {run_s:7.3f} s, {steps / run_s:12.0f} car-steps/s"
            )
    return out


def _load(name):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def jax_dtype():
    return np.dtype(jax.numpy.zeros(()).dtype)


def bench_numpy_loop(batches, duration, repeats):
    """The whole closed loop in NumPy, vectorised over scenarios, in the JAX run's dtype."""
    mod = _load("numpy_closed_loop")
    n_periods = max(1, int(round(duration / 0.015)))
    out = []
    for b in batches:
        loop = mod.NumpyClosedLoop(scenario_batch(b, duration), dtype=jax_dtype())
        # cap the NumPy work per measurement; the rate does not depend on the run length
        steps = min(n_periods, max(3, 4000 // b))
        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            loop.run(steps)
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        out.append({"batch": b, "periods": steps, "run_s": t, "car_steps_per_s": b * steps / t,
                    "dtype": str(jax_dtype())})  # fmt: skip
        print(f"  numpy loop     B={b:5d}: {b * steps / t:12.0f} car-steps/s (whole loop)")
    return out


def bench_numpy(batches, duration, repeats):
    """The NumPy plant + tire step (one controller period = n_substeps plant substeps),
    vectorised over scenarios, open loop with constant inputs (no controller), same dtype."""
    mod = _load("numpy_plant")
    from tvsjax import dynamics

    dt = jax_dtype()
    plant = mod.NumpyPlant(dynamics.PlantParams.per22(), dtype=dt)
    n_periods = max(1, int(round(duration / 0.015)))
    out = []
    for b in batches:
        # cap the NumPy work per measurement; the rate does not depend on the run length
        steps = min(n_periods, max(5, 20000 // b))

        def go(b=b, steps=steps):
            st = mod.initial(b, 10.0, dtype=dt)
            for _ in range(steps):
                st = plant.step(st, np.full(b, 0.2), np.full((b, 4), 10.0), np.zeros(b), 0.015)
            return st

        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            go()
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        out.append({"batch": b, "periods": steps, "run_s": t, "car_steps_per_s": b * steps / t})
        print(f"  numpy plant    B={b:5d}: {b * steps / t:12.0f} car-steps/s (plant only)")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench_closed_loop")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--exact-batches", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (the test suite runs this)")
    ap.add_argument(
        "--devices", type=int, default=None,
        help="CPU devices to create, as the tvsjax command does (default: one per core, "
        "tvsjax.cli.xla.cpu_device_count); the JAX loop is timed on one device and on all",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.smoke:
        args.batches, args.exact_batches, args.duration, args.repeats = [2], [1], 0.3, 1
    # as the `tvsjax` command does, before JAX's first computation (no effect if JAX already
    # runs in this process, e.g. the test suite calling main())
    apply_xla_cpu_defaults()
    apply_cpu_devices(args.devices)
    # one device and all of them, alternated (the smoke run: all of them only, one compile)
    counts = (1, None) if jax.local_device_count() > 1 and not args.smoke else (None,)

    print(f"closed loop, {args.duration} s manoeuvres, backend {jax.default_backend()},"
          f" {jax.local_device_count()} device(s)")  # fmt: skip
    jx = bench_jax(args.batches, args.duration, args.repeats, devices=counts)
    npl = bench_numpy_loop(args.batches, args.duration, args.repeats)
    by_batch = {r["batch"]: r for r in npl}
    ratios = [
        {"batch": a["batch"], "devices": a["devices"],
         "jax_over_numpy_loop": a["car_steps_per_s"] / by_batch[a["batch"]]["car_steps_per_s"]}
        for a in jx
    ]  # fmt: skip
    print("  batch devices   JAX car-steps/s   NumPy loop car-steps/s   ratio")
    for a, r in zip(jx, ratios, strict=True):
        b = by_batch[a["batch"]]
        print(
            f"  {a['batch']:5d} {a['devices']:7d} {a['car_steps_per_s']:17.0f}"
            f" {b['car_steps_per_s']:24.0f} {r['jax_over_numpy_loop']:7.1f}x"
        )
    report = {
        "duration_s": args.duration,
        "dtype": str(jax_dtype()),
        "jax_differentiable": jx,
        "numpy_closed_loop": npl,
        "ratio_jax_over_numpy_closed_loop": ratios,
        "numpy_plant_open_loop": bench_numpy(args.batches, args.duration, args.repeats),
        "jax_exact_allocator_callback": bench_jax(
            args.exact_batches, args.duration, max(1, args.repeats - 2), Allocation.EXACT
        ),
        "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "hardware": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "jax_backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "jax_version": jax.__version__,
        },
    }
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "bench_closed_loop.json"), report)
    return report


if __name__ == "__main__":
    main()
