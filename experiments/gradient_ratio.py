"""The tuner's gradient against its forward pass, at issue 11's size (1024 scenarios x 10 s).

Times, in one process with the CLI's XLA settings and one CPU device per core (as the `tvsjax`
command runs the tuner), the default job's loss on `bench_closed_loop.scenario_batch`:

- the loss alone (`tvsjax.tuning.step._loss`: forward closed loop, objective, aggregate),
- its value and gradient with respect to θ as the tuner computes it
  (`tvsjax.tuning.step._loss_and_grad`: each chunk's gradient of its weighted sum computed
  inside the chunk, per scenario with CVaR, combined through the aggregate) or, with
  `--whole-minibatch`, as JAX's reverse mode gives it through
  the whole minibatch (`jax.value_and_grad` of the loss, the tuner's method before session 16),

alternated `--repeats` times after a first call of each (medians), and reports the ratio, the
gradient's first call (trace + compile + run) and the process's peak RSS. Run one setting per
process, so that the peak RSS is that setting's:

    python experiments/gradient_ratio.py [--batch 1024] [--duration 10] [--repeats 3]
        [--[no-]save-substeps] [--whole-minibatch] [--surface-patches]
        [--out runs/gradient_ratio.json]

The simulation settings are the tuner's: `SimConfig.surface_patches` is False when no scenario
uses a road patch (`simulate.patches_off_if_unused`, as `tvsjax.tuning.loop` decides; these
scenarios use none); `--surface-patches` keeps the patch coverage in (the program before
session 22).
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import platform
import resource
import statistics
import time

import jax
import jax.numpy as jnp

from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults

HERE = pathlib.Path(__file__).resolve().parent


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_closed_loop",
                                                  HERE / "bench_closed_loop.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def measure(batch, duration, repeats, save_substeps=None, whole_minibatch=False,
            keep_patches=False):
    import equinox as eqx

    from tvsjax import simulate as sim
    from tvsjax import tune
    from tvsjax.tuning import step as S

    sc = _bench_module().scenario_batch(batch, duration)
    cfg = sim.SimConfig(duration=duration, save_substeps=save_substeps)
    if not keep_patches:  # the tuner's choice (tvsjax.tuning.loop)
        cfg = sim.patches_off_if_unused(cfg, sc)
    spec = tune.default_spec()
    objective, robust = S._static(spec)
    theta = tune.init_theta(spec.names, jax.tree.map(lambda a: a[0], sc.controller))
    args = (theta, sc, jnp.ones(batch), jnp.asarray(0.0), cfg, objective, robust)
    forward = eqx.filter_jit(S._loss)
    if whole_minibatch:
        gradient = eqx.filter_jit(eqx.filter_value_and_grad(S._loss, has_aux=True))
    else:
        gradient = S._loss_and_grad_jit

    def timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        return time.perf_counter() - t0

    first_forward, first_gradient = timed(forward), timed(gradient)
    fwd, grad = [], []
    for _ in range(repeats):
        fwd.append(timed(forward))
        grad.append(timed(gradient))
    (loss, _), g = gradient(*args)
    f, gr = statistics.median(fwd), statistics.median(grad)
    return {
        "batch": batch, "duration_s": duration, "save_substeps": sim.stores_substeps(cfg),
        "whole_minibatch": whole_minibatch, "surface_patches": cfg.surface_patches,
        "devices": jax.local_device_count(),
        "loss": float(loss), "loss_alone_s": f, "value_and_gradient_s": gr, "ratio": gr / f,
        "first_call_loss_s": first_forward, "first_call_gradient_s": first_gradient,
        "gradient_norm": float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(g)))),
        "peak_rss_GiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "machine": platform.processor() or platform.machine(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--save-substeps", action=argparse.BooleanOptionalAction, default=None,
                    help="SimConfig.save_substeps: store the plant's substeps in reverse mode "
                    "(default: automatic, on with CPU devices' chunks)")
    ap.add_argument("--whole-minibatch", action="store_true",
                    help="JAX's reverse mode through the whole minibatch (before session 16)")
    ap.add_argument("--surface-patches", action="store_true",
                    help="keep the road patches' coverage in the program (SimConfig."
                    "surface_patches; default: off where no scenario uses a patch, as the tuner)")
    ap.add_argument("--out", default="runs/gradient_ratio.json")
    args = ap.parse_args(argv)
    apply_xla_cpu_defaults()
    apply_cpu_devices()
    from tvsjax._io import write_json

    row = measure(args.batch, args.duration, args.repeats, args.save_substeps,
                  args.whole_minibatch, args.surface_patches)
    write_json(pathlib.Path(args.out), row)
    print(f"{row['batch']} x {row['duration_s']} s on {row['devices']} devices "
          f"(save_substeps={row['save_substeps']}, whole_minibatch={row['whole_minibatch']}, "
          f"surface_patches={row['surface_patches']}): "
          f"loss alone {row['loss_alone_s']:.3f} s, value and gradient "
          f"{row['value_and_gradient_s']:.3f} s, ratio {row['ratio']:.2f}x; first gradient "
          f"call {row['first_call_gradient_s']:.1f} s; peak RSS {row['peak_rss_GiB']:.2f} GiB; "
          f"loss {row['loss']:.6f}, |grad| {row['gradient_norm']:.6g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
