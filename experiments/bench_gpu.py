"""One-command accelerator benchmark: closed-loop car-steps/s at large batches, one tuning step,
peak device memory. Runs unchanged on CPU (use --smoke there) and on a GPU.

Reports, on the default JAX device:

- closed-loop car-steps/s of `simulate_batch` (differentiable allocator, the benchmark's mixed
  manoeuvre set, `--duration` seconds) for each batch in `--batches` (default 1e4, 1e5, 1e6);
  batches above `--chunk` scenarios run as several calls of one compiled chunk (the trace of a
  1e6 batch would not fit), the time covers all chunks; the settings are
  `experiments/bench_closed_loop.py`'s (no road patch coverage: no scenario uses a patch);
- the tuner's loss-and-gradient step (`tvsjax.tune.make_loss`, reverse mode through the
  checkpointed loop) at `--tune-batch` x `--tune-duration` (default 4096 x 10 s): compile+first
  call, step time, and the forward simulation of the same batch for the gradient/forward ratio
  (`--[no-]save-substeps`: `SimConfig.save_substeps`, faster for more memory; default
  automatic: on with CPU devices' chunks, off on GPUs, which run a device's slice as one vmap;
  one setting per process, so that the peak memory below is that setting's);
- peak device memory (`Device.memory_stats()["peak_bytes_in_use"]` where the backend reports
  it; on CPU the process's peak RSS instead) and the device description.

    python experiments/bench_gpu.py [--out runs/bench_gpu] [--batches 10000 100000 1000000]
        [--duration 1.0] [--chunk 262144] [--tune-batch 4096] [--tune-duration 10]
        [--[no-]save-substeps] [--smoke]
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
import jax.numpy as jnp
import numpy as np

from tvsjax import simulate as sim
from tvsjax import tune
from tvsjax._io import write_json
from tvsjax._progress import compiling

HERE = pathlib.Path(__file__).resolve().parent


def _bench_module():
    spec = importlib.util.spec_from_file_location(
        "bench_closed_loop", HERE / "bench_closed_loop.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def device_memory() -> dict:
    dev = jax.devices()[0]
    stats = None
    try:
        stats = dev.memory_stats()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        stats = None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if stats and "peak_bytes_in_use" in stats:
        return {"peak_device_MiB": stats["peak_bytes_in_use"] / 2**20, "peak_rss_MiB": rss}
    return {"peak_device_MiB": None, "peak_rss_MiB": rss}


def bench_batches(batches, duration, chunk, repeats):
    bench = _bench_module()
    rows = []
    for b in batches:
        size = min(b, chunk)
        n_chunks = -(-b // size)
        sc = bench.scenario_batch(size, duration)
        cfg = sim.patches_off_if_unused(sim.SimConfig(duration=duration), sc)  # bench_closed_loop's
        n_periods = sim.n_periods(cfg, float(sc.controller.period))
        compiling("closed-loop simulation", size)
        t0 = time.perf_counter()
        jax.block_until_ready(sim.simulate_batch(sc, cfg))
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(n_chunks):
                out = sim.simulate_batch(sc, cfg)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        steps = n_chunks * size * n_periods
        rows.append(
            {
                "batch": n_chunks * size,
                "chunk": size,
                "periods": n_periods,
                "compile_and_first_s": first,
                "run_s": t,
                "car_steps_per_s": steps / t,
                "numerical_failures": int(np.sum(np.asarray(out.status) & sim.Status.NUMERICAL)),
            }
        )
        print(f"  B={n_chunks * size:8d} (chunk {size}): {steps / t:14.0f} car-steps/s")
    return rows


def bench_tuning(batch, duration, repeats, save_substeps=None):
    bench = _bench_module()
    sc = bench.scenario_batch(batch, duration)
    cfg = sim.SimConfig(duration=duration, save_substeps=save_substeps)
    cfg = sim.patches_off_if_unused(cfg, sc)  # the tuner's choice (tvsjax.tuning.loop)
    spec = tune.default_spec()
    f = tune.make_loss(spec, cfg)
    cp0 = jax.tree.map(lambda a: a[0], sc.controller)
    theta = tune.init_theta(spec.names, cp0)
    w = jnp.ones(batch)
    compiling("tuning step (loss and gradient)", batch)
    t0 = time.perf_counter()
    jax.block_until_ready(f(theta, sc, w))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        (loss, _), g = f(theta, sc, w)
        jax.block_until_ready(g)
        times.append(time.perf_counter() - t0)
    grad_s = statistics.median(times)
    compiling("forward simulation", batch)
    jax.block_until_ready(sim.simulate_batch(sc, cfg))
    fwd = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(sim.simulate_batch(sc, cfg))
        fwd.append(time.perf_counter() - t0)
    fwd_s = statistics.median(fwd)
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
    row = {
        "batch": batch,
        "duration_s": duration,
        "save_substeps": sim.stores_substeps(cfg),
        "compile_and_first_s": first,
        "step_s": grad_s,
        "forward_s": fwd_s,
        "gradient_over_forward": grad_s / fwd_s,
        "loss": float(loss),
        "grad_finite": finite,
    }
    print(
        f"  tuning step {batch}x{duration:g} s: compile+first {first:.1f} s, step {grad_s:.3f} s,"
        f" forward {fwd_s:.3f} s, ratio {grad_s / fwd_s:.2f}"
    )
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench_gpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--chunk", type=int, default=262_144)
    ap.add_argument("--tune-batch", type=int, default=4096)
    ap.add_argument("--tune-duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--save-substeps", action=argparse.BooleanOptionalAction, default=None,
                    help="tuning step with SimConfig.save_substeps (faster, more memory; "
                    "default: automatic, on with CPU devices' chunks, off on GPUs)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (the test suite runs this)")
    args = ap.parse_args(argv)
    if args.smoke:  # bench_closed_loop.py --smoke's shapes (its compiled loop is reused), chunked
        args.batches, args.duration, args.chunk = [2, 4], 0.3, 2
        args.tune_batch, args.tune_duration, args.repeats = 2, 0.3, 1
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), {len(jax.devices())} device(s)")
    report = {
        "device": {
            "backend": jax.default_backend(),
            "kind": dev.device_kind,
            "count": len(jax.devices()),
            "jax_version": jax.__version__,
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
        },
        "closed_loop": bench_batches(args.batches, args.duration, args.chunk, args.repeats),
        "tuning_step": bench_tuning(args.tune_batch, args.tune_duration, args.repeats,
                                    args.save_substeps),
    }
    report["memory"] = device_memory()
    print(f"  memory: {report['memory']}")
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "bench_gpu.json"), report)
    return report


if __name__ == "__main__":
    main()
