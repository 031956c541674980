"""Fixed-μ vs friction-adaptive torque vectoring on a μ-step course and a split-μ course.

The PER22 car and controller (TVS_SPEC 6–7, differentiable allocator) with the seed-003 friction
estimator in the loop (`tvsjax.estimation.adaptive.simulate`). Courses (path-following driver,
pure pursuit, `tvsjax.driver`):

- `mu_step`: a weave (lateral amplitude `A` = 1 m, wavelength 40 m) at 15 m/s target speed on dry
  asphalt, turning into packed snow at ground X = 100 m (`Surface.mu_step`), to X = 240 m;
- `split_mu`: the left wheels on packed snow and the right on dry asphalt over the whole course
  (`Surface.split`); a gentle weave (0.4 m, 30 m) at 12 m/s to X = 90 m, then full pedal on a
  straight line to X = 200 m.

Controllers (rows): `fixed dry` (PER22's controller as is: dry-road tire friction and yaw
ceiling), `adaptive class` (the estimate's class friction, with hysteresis), `adaptive
continuous` (the continuous friction scale of the C₀ estimate), and `fixed snow` (the
controller told "packed snow" from the start: the conservative bound). Adaptation scales the
controller tire's λ_μ (so its F_y estimate and the slip limit T_SL through F_xmax) and the yaw
ceiling r_max(V) (`adaptive.adapt_controller`).

Printed table and `--out/summary.json`: peak |β| [deg], spun (|β| > 0.5 rad or |r| > 4 rad/s),
yaw tracking RMS |r − r_ref| [rad/s] (each controller against its own reference), RMS and peak
lateral path offset [m], time to the finish line [s] (DNF: not reached), the friction scale the
controller used at the end, the adaptation delay [s] (from the CoG reaching the surface change
to the controller's friction scale first falling to <= 0.7) and the estimator's final class.
Figure `--out/adaptive_tv.png`.

    python3 experiments/seed003_adaptive_tv.py --out runs/adaptive
    python3 experiments/seed003_adaptive_tv.py --out /tmp/atv --smoke   # 1 course, 2 rows, 2 s
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("MPLBACKEND", "Agg")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tvsjax import manoeuvres as man  # noqa: E402
from tvsjax import surface as srf  # noqa: E402
from tvsjax.dynamics import PlantParams  # noqa: E402
from tvsjax.estimation import adaptive  # noqa: E402
from tvsjax.estimation import friction as fr  # noqa: E402
from tvsjax.simulate import Scenario  # noqa: E402

PERIOD = 0.015
ROWS = (("fixed dry", "none", 1.0), ("adaptive class", "class", 1.0),
        ("adaptive continuous", "continuous", 1.0),
        ("fixed snow", "none", srf.PRESETS["packed_snow"][0]))  # fmt: skip


def _weave(x, x0, x1, amp, wavelength):
    """Lateral offset of a weave between x0 and x1 with smooth (half-cosine) ends."""
    env = np.clip((x - x0) / 10.0, 0, 1) * np.clip((x1 - x) / 10.0, 0, 1)
    return amp * env * np.sin(2 * np.pi * (x - x0) / wavelength)


def courses(smoke: bool) -> dict[str, dict]:
    xs = np.linspace(-5.0, 300.0, man.N_PATH)
    step_path = (xs, _weave(xs, 10.0, 290.0, 1.0, 40.0))
    split_path = (xs, _weave(xs, 10.0, 90.0, 0.4, 30.0))
    out = {
        "mu_step": dict(
            manoeuvre=man.make(duration=18.0, v0=15.0, path=step_path, speed=((0.0,), (15.0,))),
            surface=srf.Surface.mu_step("dry", "packed_snow", x_step=100.0),
            x_finish=240.0, duration=18.0, path=step_path, x_change=100.0,
        ),
        "split_mu": dict(
            manoeuvre=man.make(duration=14.0, v0=12.0, path=split_path,
                               speed=((0.0,), (12.0,)),
                               pedal=((0.0, 7.5), (0.0, 1.0), (0.0, 1.0))),
            surface=srf.Surface.split("packed_snow", "dry"),
            x_finish=200.0, duration=14.0, path=split_path, x_change=0.0,
        ),
    }  # fmt: skip
    if smoke:
        out = {"mu_step": dict(out["mu_step"], duration=2.0, x_finish=20.0)}
    return out


def _offset(path, x, y):
    """Lateral offset [m] of the CoG from the path polyline (nearest vertex distance, signed by
    the path's y at that x; the paths here are graphs y(x))."""
    return y - np.interp(x, path[0], path[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--smoke", action="store_true", help="tiny size for the test suite")
    args = ap.parse_args(argv)
    from tvsjax._io import save_figure, write_json

    rows = ROWS[:2] if args.smoke else ROWS
    cs = courses(args.smoke)
    base_plant = PlantParams.per22()
    est = fr.FrictionEstimatorParams.from_plant(base_plant)
    t0 = time.perf_counter()
    results, traces = [], {}
    for cname, c in cs.items():
        n = int(round(c["duration"] / PERIOD))
        scen = Scenario.default(c["manoeuvre"])
        scen = eqx.tree_at(lambda s: s.plant, scen, PlantParams.per22(surface=c["surface"]))
        batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[scen] * len(rows))
        modes = jnp.asarray([adaptive.MODES[m] for _, m, _ in rows], dtype=jnp.int32)
        scales = jnp.asarray([s for *_, s in rows])
        run = eqx.filter_jit(jax.vmap(lambda sc, m, f, n=n: adaptive.simulate(sc, est, n, m, f)))
        rec = jax.device_get(run(batch, modes, scales))
        for i, (label, *_rest) in enumerate(rows):
            r = {k: np.asarray(v[i]) for k, v in rec.items()}
            k = jax.device_get(adaptive.kpis(r, x_finish=c["x_finish"]))
            off = _offset(c["path"], r["x"], r["y"])
            cls = int(r["est_class_index"][-1])
            # adaptation delay: from the CoG reaching the surface change to the controller's
            # friction scale first falling below 0.7
            t_change = float(r["t"][np.argmax(r["x"] >= c["x_change"])])
            low = (r["t"] >= t_change) & (r["mu_used"] <= 0.7)
            delay = float(r["t"][np.argmax(low)] - t_change) if low.any() else None
            results.append(dict(
                course=cname, controller=label, beta_peak_deg=math.degrees(float(k["beta_peak"])),
                spun=bool(k["spun"]), yaw_rms=float(k["yaw_rms"]),
                offset_rms=float(np.sqrt(np.mean(off**2))), offset_peak=float(np.max(np.abs(off))),
                time_s=float(k["time"]) if np.isfinite(k["time"]) else None,
                mu_used_final=float(r["mu_used"][-1]),
                est_class_final=est.class_names[cls] if cls >= 0 else "not enough excitation",
                c0_final=float(r["est_c0"][-1]), finite=bool(np.all(r["finite"])),
                adapt_delay_s=delay,
            ))  # fmt: skip
            traces[(cname, label)] = r
    wall = time.perf_counter() - t0

    os.makedirs(args.out, exist_ok=True)
    save_figure(_figure(cs, rows, traces), os.path.join(args.out, "adaptive_tv.png"))
    write_json(os.path.join(args.out, "summary.json"),
               dict(smoke=args.smoke, results=results, wall_s=wall))  # fmt: skip
    print(f"{'course':9s} {'controller':20s} {'beta_pk':>7s} {'spun':>5s} {'yaw_rms':>7s} "
          f"{'off_rms':>7s} {'off_pk':>6s} {'time':>6s} {'mu_end':>6s} {'delay':>6s} "
          f"{'class':12s}")  # fmt: skip
    for m in results:
        print(f"{m['course']:9s} {m['controller']:20s} {m['beta_peak_deg']:7.2f} "
              f"{str(m['spun']):>5s} {m['yaw_rms']:7.3f} {m['offset_rms']:7.3f} "
              f"{m['offset_peak']:6.2f} {_t(m['time_s'])} {m['mu_used_final']:6.2f} "
              f"{_d(m['adapt_delay_s'])} {m['est_class_final']}")  # fmt: skip
    print(f"wrote {args.out} ({len(results)} runs, {wall:.1f} s incl. compile)")
    return 0


def _t(v) -> str:
    return "   DNF" if v is None else f"{v:6.2f}"


def _d(v) -> str:
    return "     -" if v is None else f"{v:6.2f}"


def _figure(cs, rows, traces):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6 * len(cs), 9), constrained_layout=True)
    axes = fig.subplots(3, len(cs), squeeze=False)
    for j, cname in enumerate(cs):
        for i, (label, *_r) in enumerate(rows):
            r = traces[(cname, label)]
            axes[0, j].plot(r["x"], r["y"], color=f"C{i}", label=label)
            axes[1, j].plot(r["t"], np.rad2deg(r["beta"]), color=f"C{i}")
            axes[2, j].plot(r["t"], r["mu_used"], color=f"C{i}")
        axes[0, j].plot(*cs[cname]["path"], "k:", lw=0.8, label="path")
        axes[0, j].set(title=cname, xlabel="X [m]", ylabel="Y [m]",
                       xlim=(0, cs[cname]["x_finish"] + 10))  # fmt: skip
        axes[0, j].legend(fontsize=7)
        axes[1, j].set(xlabel="t [s]", ylabel="sideslip β [deg]")
        axes[2, j].set(xlabel="t [s]", ylabel="friction scale used [-]", ylim=(0, 1.1))
    return fig


if __name__ == "__main__":
    sys.exit(main())
