"""Benchmark: tire-force evaluation for 10^6 tires, jit-compiled JAX vs plain NumPy.

Both evaluate the same equations (TVS_SPEC 4) on the same random operating points: the JAX
side is `tvsjax.tire.tire_forces` + `fx_max` under `jax.jit`; the NumPy side is a direct,
vectorised transcription (scipy's PchipInterpolator for C(F_z)). Compile time is reported
separately; run times are medians over repeats, with `block_until_ready`.

    python experiments/bench_tire.py --out runs/bench_tire [--n 1000000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import PchipInterpolator

from tvsjax import tire
from tvsjax._io import write_json


def numpy_forces(p: dict, fz, alpha, slip):
    """TVS_SPEC 4 in NumPy: (fx, fy, fx_max) for arrays of loads/slip angles/slip ratios."""
    fzc = np.clip(fz, tire.FZ_FLOOR, p["c_fz"][-1])
    kx = np.polyval(p["kx_coef"], fzc)
    mux = np.polyval(p["mux_coef"], fzc)
    muy = np.polyval(p["muy_coef"], fzc)
    c = PchipInterpolator(p["c_fz"], p["c_val"])(fzc)
    a, b, cc, d = p["r_coef"]
    t = np.tan(alpha)
    abar = c * t / (muy * fz)
    sbar = kx * slip / (mux * fz)
    k = np.hypot(abar, sbar)
    r = a * np.expm1(b * k) + cc * np.expm1(d * k)
    eta0 = c * mux / (kx * muy)
    eta = np.where(k <= 2 * np.pi, 0.5 * (1 + eta0) - 0.5 * (1 - eta0) * np.cos(k / 2), 1.0)
    den = np.sqrt(slip**2 + eta**2 * t**2)
    fx = mux * fz * r * slip / den
    fy = muy * fz * r * eta * t / den
    kl = np.log(cc * d / (-a * b)) / (b - d)
    smax = np.sqrt(np.maximum(kl**2 - abar**2, 0.0)) * mux * fz / kx
    etal = 0.5 * (1 + eta0) - 0.5 * (1 - eta0) * np.cos(kl / 2)
    rl = a * np.expm1(b * kl) + cc * np.expm1(d * kl)
    fxm = mux * fz * rl * smax / np.sqrt(smax**2 + etal**2 * t**2)
    return fx, fy, fxm


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench_tire")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    fz = rng.uniform(150.0, 1300.0, args.n).astype(np.float32)
    alpha = rng.uniform(-0.25, 0.25, args.n).astype(np.float32)
    slip = rng.uniform(-0.15, 0.15, args.n).astype(np.float32)
    params = tire.TireParams.per22()

    @jax.jit
    def jax_forces(fz, alpha, slip):
        fx, fy = tire.tire_forces(params, fz, alpha, slip)
        return fx, fy, tire.fx_max(params, fz, alpha)

    dfz, dal, dsl = (jnp.asarray(x) for x in (fz, alpha, slip))
    t0 = time.perf_counter()
    jax.block_until_ready(jax_forces(dfz, dal, dsl))
    compile_s = time.perf_counter() - t0
    jax_s = _median_time(lambda: jax.block_until_ready(jax_forces(dfz, dal, dsl)), args.repeats)

    p = {k: np.asarray(v, np.float64) for k, v in params.to_dict().items()}
    f64 = [x.astype(np.float64) for x in (fz, alpha, slip)]
    np_s = _median_time(lambda: numpy_forces(p, *f64), args.repeats)

    # agreement between the two (float32 JAX vs float64 NumPy)
    jx = [np.asarray(x) for x in jax_forces(dfz, dal, dsl)]
    nx = numpy_forces(p, *f64)
    max_err = max(float(np.max(np.abs(a - b))) for a, b in zip(jx, nx, strict=True))

    report = {
        "n_tires": args.n,
        "jax_compile_s": compile_s,
        "jax_run_s_median": jax_s,
        "numpy_run_s_median": np_s,
        "speedup_numpy_over_jax": np_s / jax_s,
        "max_abs_difference_N": max_err,
        "outputs": "fx, fy, fx_max per tire",
        "dtype": {"jax": "float32", "numpy": "float64"},
        "hardware": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "jax_backend": jax.default_backend(),
            "jax_version": jax.__version__,
        },
    }
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "bench_tire.json"), report)
    print(
        f"{args.n} tires: JAX jit {jax_s * 1e3:.1f} ms (compile {compile_s:.2f} s), "
        f"NumPy {np_s * 1e3:.1f} ms, ratio {np_s / jax_s:.1f}x; max |diff| {max_err:.3g} N"
    )
    return report


if __name__ == "__main__":
    main()
