"""Benchmark: scenarios per second of a Sobol sweep, local backend vs Ray on local workers.

A scrambled Sobol design over five parameters (CoG height, road friction, mass, lateral tire
scaling, yaw P gain) of a step steer at 15 m/s, `--duration` s long (default 10 s = 667
controller periods), run with `tvsjax.sweep.run_sweep`:

- `local`: this process, one compiled chunk function (sharded over its JAX devices if more);
- `ray`: a local Ray instance with `--workers` actors of 1 CPU each (each compiles once).

Compile time and run time are reported separately (`compile_s`: ahead-of-time compilation,
the slowest actor for Ray; `run_s`: all chunks, results copied to the host and written);
scenarios/s = n / run_s, car-steps/s = n · periods / run_s. One timed run per backend (a sweep
of thousands of closed loops is its own repeat; the chunks are the samples). Writes
`bench_sweep.json` into `--out`.

    python experiments/bench_sweep.py --out runs/bench_sweep [--n 4096] [--chunk 256]
        [--duration 10] [--backends local ray] [--workers 2]
    python experiments/bench_sweep.py --smoke --out DIR     (8 points, 0.5 s, for the tests)
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import shutil
import sys
import tempfile
import time

import jax

from tvsjax import sweep
from tvsjax._io import write_json


def spec_doc(n: int, chunk: int, duration: float) -> dict:
    import tomllib

    doc = tomllib.loads(sweep.EXAMPLE_SPEC)
    doc["sweep"].update(design="sobol", n=n, chunk=chunk, seed=0)
    doc["simulation"]["duration"] = duration
    doc["scenario"][0].update(duration=duration, t_step=min(1.0, duration / 5))
    return doc


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--backends", nargs="+", default=["local", "ray"], choices=["local", "ray"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--smoke", action="store_true", help="8 points of 0.5 s, chunk 4")
    args = ap.parse_args(argv)
    if args.smoke:
        args.n, args.chunk, args.duration = 8, 4, 0.5
    spec = sweep.parse_spec(spec_doc(args.n, args.chunk, args.duration), source="bench")
    periods = round(args.duration / 0.015)
    results = {}
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_sweep-"))
    try:
        for name in args.backends:
            if name == "ray":
                try:
                    import ray  # noqa: F401
                except ImportError:
                    results[name] = {"skipped": "ray not installed"}
                    continue
                backend = sweep.RayBackend(
                    workers=args.workers, num_cpus=1, cache_dir=str(work / "jax_cache")
                )
            else:
                backend = sweep.LocalBackend()
            t0 = time.perf_counter()
            res = sweep.run_sweep(
                spec, work / name, backend=backend, figures=False, progress=not args.smoke
            )
            wall = time.perf_counter() - t0
            t = res.summary["timing"]
            results[name] = {
                "compile_s": t["compile_s"],
                "run_s": t["run_s"],
                "wall_s": wall,
                "scenarios_per_s": args.n / t["run_s"],
                "car_steps_per_s": args.n * periods / t["run_s"],
                "status_counts": res.summary["status_counts"],
                "backend": res.summary["backend"],
            }
            print(
                f"{name}: compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s, "
                f"{args.n / t['run_s']:.1f} scenarios/s, "
                f"{args.n * periods / t['run_s']:.3g} car-steps/s",
                file=sys.stderr,
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report = {
        "what": "Sobol sweep, 5 parameters, step steer at 15 m/s",
        "n": args.n,
        "chunk": args.chunk,
        "duration_s": args.duration,
        "periods": periods,
        "smoke": args.smoke,
        "hardware": {
            "machine": platform.machine(),
            "processor": platform.processor() or platform.platform(),
            "cpu_count": os.cpu_count(),
            "jax_backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "load_avg_at_end": os.getloadavg(),
        },
        "jax_version": jax.__version__,
        "results": results,
    }
    write_json(args.out / "bench_sweep.json", report)
    return report


if __name__ == "__main__":
    main()
