"""Benchmark: closed-loop car-steps per second of the batched simulator.

Reports, on this machine, for batches of B scenarios (default 1, 64, 1024, 4096) of a mixed
manoeuvre set (constant-velocity turns, step steer, skidpad, acceleration, braking):

- compile time (first call) and run time (median of repeats, `block_until_ready`) of
  `simulate_batch` with the differentiable allocator (and, as `tvsjax simulate` and the tuner
  run it, without the road patch coverage that no scenario here uses), as controller periods
  × scenarios per second ("car-steps/s"; each period is `PlantParams.n_substeps` plant
  substeps, so plant steps/s is that times larger); on one device and, where there are
  several, split over all of them (`tvsjax.devices`; the script creates one CPU device per
  core as the `tvsjax` command does, `--devices N` to choose);
- (a) the whole closed loop in NumPy (`experiments/numpy_closed_loop.py`: driver, controller,
  the allocator's closed-form solver, plant), vectorised over scenarios, in the SAME dtype as
  the JAX run, and the ratio JAX / NumPy of car-steps/s measured in this run; and the NumPy
  plant alone (`experiments/numpy_plant.py`, open loop, same dtype) for reference;
- every JAX program (each batch and device count) is compiled first; then their repeats and
  the NumPy loop's are alternated in rounds (`alternate`), so each ratio is also given per
  round: the JAX / NumPy ratio and the car-steps/s of each batch over the next smaller one
  (`batch_scaling`), as the geometric mean of the rounds with ±2 standard errors
  (`paired_ratio`; the best repeat is in the JSON too);
- (b) the validation path: the same closed loop with the exact qpsolvers allocator called for
  each scenario and controller step through `jax.pure_callback` (`Allocation.EXACT`);
- the peak resident memory of the process.

    python experiments/bench_closed_loop.py --out runs/bench_closed_loop [--batches 1 64 1024 4096]
        [--duration 2.0] [--repeats 3] [--exact-batches 1 16] [--devices N]
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import pathlib
import platform
import resource
import statistics
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from tvsjax import manoeuvres as man
from tvsjax import simulate as sim
from tvsjax._io import write_json
from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults
from tvsjax.controller import Allocation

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


class Timed(NamedTuple):
    """One measured program: `call()` runs it once to completion, `steps` car-steps (controller
    periods × scenarios) a call, each period `substeps` plant substeps (0: not a JAX loop)."""

    call: Callable[[], Any]
    steps: int
    substeps: int = 0


def alternate(calls: dict, repeats: int) -> dict:
    """Seconds of `repeats` calls of each of `calls` ({key: callable}), alternated in rounds:
    each round calls every one once, in reverse order on odd rounds (so neither the first nor
    the last place of a round favours one of them), so that machine drift hits them alike
    (the development VM's speed wanders by 20-30 % over minutes, docs/timings.md)."""
    runs = {key: [] for key in calls}
    keys = list(calls)
    for i in range(repeats):
        for key in keys if i % 2 == 0 else keys[::-1]:
            t0 = time.perf_counter()
            calls[key]()
            runs[key].append(time.perf_counter() - t0)
    return runs


def paired_ratio(num: list[float], den: list[float]) -> dict:
    """The ratio num / den of two quantities measured in the same rounds (`alternate`): the
    geometric mean of the per-round ratios and its band of ±2 standard errors of their
    logarithm (about 95 % for a normal spread; None with a single round)."""
    logs = [math.log(a / b) for a, b in zip(num, den, strict=True)]
    m = statistics.fmean(logs)
    se = statistics.stdev(logs) / math.sqrt(len(logs)) if len(logs) > 1 else None
    return {
        "geomean": math.exp(m),
        "low": None if se is None else math.exp(m - 2 * se),
        "high": None if se is None else math.exp(m + 2 * se),
        "rounds": len(logs),
    }


def _band(r: dict) -> str:
    if r["low"] is None:
        return f"{r['geomean']:.3f} (1 round)"
    return f"{r['geomean']:.3f} [{r['low']:.3f}, {r['high']:.3f}] over {r['rounds']} rounds"


def jax_calls(batches, duration, allocation=Allocation.DIFFERENTIABLE, devices=(None,)):
    """`simulate_batch` at each batch on each device count of `devices` (None = every local
    device; 1 = one), each compiled (and run) once here. Returns ({(b, d): Timed}, {(b, d):
    (first call seconds, result, devices it ran on)}). The settings are `tvsjax simulate`'s
    and the tuner's: no road patch coverage, since no scenario uses a patch
    (`simulate.patches_off_if_unused`; the NumPy loop has no patches either, so both do the
    same work)."""
    calls, first = {}, {}
    for b in batches:
        sc = scenario_batch(b, duration)
        cfg = sim.patches_off_if_unused(sim.SimConfig(duration=duration, allocation=allocation), sc)
        steps = b * sim.n_periods(cfg, float(sc.controller.period))
        for d in devices:
            def call(sc=sc, cfg=cfg, d=d):
                return jax.block_until_ready(sim.simulate_batch(sc, cfg, devices=d))

            t0 = time.perf_counter()
            res = call()
            first[b, d] = (time.perf_counter() - t0, res, sim.batch_devices(b, cfg, d))
            calls[b, d] = Timed(call, steps, int(sc.plant.n_substeps))
    return calls, first


def jax_rows(calls, first, runs, allocation):
    """The benchmark's rows (and printed lines) of `jax_calls`' programs timed in `runs`."""
    out = []
    for (b, d), timed in calls.items():
        t_first, res, used = first[b, d]
        run_s = statistics.median(runs[b, d])
        steps = timed.steps
        row = {
            "batch": b,
            "devices": used,
            "periods_per_scenario": steps // b,
            "compile_s": max(t_first - run_s, 0.0),
            "run_s": run_s,
            "best_run_s": min(runs[b, d]),
            "car_steps_per_s": steps / run_s,
            "plant_steps_per_s": steps * timed.substeps / run_s,
            "numerical_failures": int(np.sum(np.asarray(res.status) & sim.Status.NUMERICAL)),
        }
        out.append(row)
        print(
            f"  {allocation.value:14s} B={b:5d} on {used:2d} device(s): compile"
            f" {row['compile_s']:6.1f} s, run {run_s:7.3f} s, {steps / run_s:12.0f} car-steps/s"
        )
    return out


def bench_jax(batches, duration, repeats, allocation=Allocation.DIFFERENTIABLE, devices=(None,)):
    """`simulate_batch` at each batch, on each device count of `devices`: every (batch, device
    count) compiled first, then their repeats alternated (`alternate`)."""
    calls, first = jax_calls(batches, duration, allocation, devices)
    runs = alternate({k: t.call for k, t in calls.items()}, repeats)
    return jax_rows(calls, first, runs, allocation)


def _load(name):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def jax_dtype():
    return np.dtype(jax.numpy.zeros(()).dtype)


def numpy_loop_calls(batches, duration) -> dict:
    """The whole closed loop in NumPy (`numpy_closed_loop.py`), vectorised over scenarios, in
    the JAX run's dtype, one `Timed` per batch (each run once here, as a warm-up)."""
    mod = _load("numpy_closed_loop")
    n_periods = max(1, int(round(duration / 0.015)))
    calls = {}
    for b in batches:
        loop = mod.NumpyClosedLoop(scenario_batch(b, duration), dtype=jax_dtype())
        # cap the NumPy work per measurement; the rate does not depend on the run length
        steps = min(n_periods, max(3, 4000 // b))
        calls[b] = Timed(lambda loop=loop, steps=steps: loop.run(steps), b * steps)
        calls[b].call()
    return calls


def numpy_loop_rows(calls, runs) -> list[dict]:
    out = []
    for b, timed in calls.items():
        t = statistics.median(runs[b])
        out.append({"batch": b, "periods": timed.steps // b, "run_s": t,
                    "car_steps_per_s": timed.steps / t, "dtype": str(jax_dtype())})  # fmt: skip
        print(f"  numpy loop     B={b:5d}: {timed.steps / t:12.0f} car-steps/s (whole loop)")
    return out


def rates(timed: Timed, seconds: list[float]) -> list[float]:
    return [timed.steps / t for t in seconds]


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
    jcalls, first = jax_calls(args.batches, args.duration, devices=counts)
    ncalls = numpy_loop_calls(args.batches, args.duration)
    # the JAX programs and the NumPy loop alternated in the same rounds: every ratio below is
    # of quantities measured at the same moments, per round
    timed = {("jax", *k): t.call for k, t in jcalls.items()}
    timed.update({("numpy", b): t.call for b, t in ncalls.items()})
    runs = alternate(timed, args.repeats)
    jruns = {k[1:]: v for k, v in runs.items() if k[0] == "jax"}
    nruns = {k[1]: v for k, v in runs.items() if k[0] == "numpy"}
    jx = jax_rows(jcalls, first, jruns, Allocation.DIFFERENTIABLE)
    npl = numpy_loop_rows(ncalls, nruns)
    by_batch = {r["batch"]: r for r in npl}
    row_of = dict(zip(jcalls, jx, strict=True))
    ratios = []
    print("  batch devices   JAX car-steps/s   NumPy loop car-steps/s   ratio of medians;"
          " per round")  # fmt: skip
    for (b, d), a in row_of.items():
        per_round = paired_ratio(rates(jcalls[b, d], jruns[b, d]), rates(ncalls[b], nruns[b]))
        r = {"batch": b, "devices": a["devices"],
             "jax_over_numpy_loop": a["car_steps_per_s"] / by_batch[b]["car_steps_per_s"],
             "per_round": per_round}  # fmt: skip
        ratios.append(r)
        print(
            f"  {b:5d} {a['devices']:7d} {a['car_steps_per_s']:17.0f}"
            f" {by_batch[b]['car_steps_per_s']:24.0f} {r['jax_over_numpy_loop']:7.1f}x;"
            f" {_band(per_round)}"
        )
    # car-steps/s of each batch against the next smaller one on the same device count, per
    # round (the target: non-decreasing from 1024 to 4096)
    scaling = []
    sizes = sorted(set(args.batches))
    for d in counts:
        for small, large in zip(sizes[:-1], sizes[1:], strict=True):
            per_round = paired_ratio(rates(jcalls[large, d], jruns[large, d]),
                                     rates(jcalls[small, d], jruns[small, d]))  # fmt: skip
            used = row_of[large, d]["devices"]
            scaling.append({"from_batch": small, "to_batch": large, "devices": used,
                            "rate_ratio": per_round})  # fmt: skip
            print(f"  car-steps/s at B={large} over B={small} on {used} device(s):"
                  f" {_band(per_round)}")  # fmt: skip
    report = {
        "duration_s": args.duration,
        "dtype": str(jax_dtype()),
        "jax_differentiable": jx,
        "numpy_closed_loop": npl,
        "ratio_jax_over_numpy_closed_loop": ratios,
        "batch_scaling": scaling,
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
