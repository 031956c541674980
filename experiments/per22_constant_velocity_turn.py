"""PER's Simulink study: the PER22 car in a constant-velocity turn, with and without TV.

At each target speed (6, 9, 12, 15, 18, 21 and 25 m/s) the car drives straight, the steering
wheel is ramped at t = 3 s over 1 s to a fixed angle (60 deg by default, > 0 a right turn)
and held to t = 20 s, while the driver holds the speed (`tvsjax.manoeuvres.
constant_velocity_turn`). Each speed runs with the torque vectoring controller (the
differentiable allocator) and with the no-TV baseline (allocation "equal": pedal torque split
equally, same limits); all 14 runs are two batched calls (one per allocation).

Writes into `--out`:

- `yaw_rate.png`: yaw rate r [rad/s] against time, one panel per speed, TV and no TV (with
  the controller's friction-limited reference r_ref dashed);
- `steady.png`: steady yaw rate, lateral acceleration and actual speed against target speed;
- `summary.json`: per speed and controller the steady yaw rate [rad/s], steady reference
  [rad/s], steady lateral acceleration [m/s^2 and g], steady body sideslip [rad] and actual
  speed [m/s] (the driver may not hold the target; means over
  the last `steady_window_s` = 2 s), the yaw-rate tracking RMS [rad/s] and the run status;
- `config.toml`: the resolved simulation job (`tvsjax simulate config.toml` reruns the TV
  half).

    python3 experiments/per22_constant_velocity_turn.py --out runs/cvt
    python3 experiments/per22_constant_velocity_turn.py --out /tmp/cvt --smoke   # 2 speeds, 2 s

`--smoke` (run by the test suite) uses 2 speeds, 2 s and a ramp at 0.5 s, with a steady
window of 0.5 s; its numbers only show that the pipeline works.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402

SPEEDS = (6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 25.0)
"""Target speeds of PER's study [m/s]."""
G = 9.81


def _settings(smoke: bool, steer_deg: float) -> dict:
    if smoke:
        return dict(speeds=(9.0, 15.0), duration=2.0, t_ramp=0.5, ramp_time=0.5,
                    steady_window=0.5, steer_deg=steer_deg)  # fmt: skip
    return dict(speeds=SPEEDS, duration=20.0, t_ramp=3.0, ramp_time=1.0, steady_window=2.0,
                steer_deg=steer_deg)  # fmt: skip


def job_document(s: dict, preset: str = "per22") -> dict:
    """The simulation job of the study (`tvsjax.config` format) with a controller preset."""
    doc = {
        "simulation": {"duration": s["duration"], "allocation": "differentiable"},
        "scenario": [
            {
                "kind": "constant_velocity_turn",
                "name": "cvt",
                "speed": list(s["speeds"]),
                "steer_deg": s["steer_deg"],
                "t_ramp": s["t_ramp"],
                "ramp_time": s["ramp_time"],
                "duration": s["duration"],
            }
        ],
    }
    if preset != "per22":
        doc["controller"] = {"preset": preset}
    return doc


def _steady(tr, i: int, t0: float, t1: float) -> dict:
    t = np.asarray(tr.t[i])
    m = (t > t0 + 1e-9) & (t <= t1 + 1e-9)
    vx, vy = np.asarray(tr.vx[i]), np.asarray(tr.vy[i])
    return {
        "yaw_rate": float(np.mean(np.asarray(tr.r[i])[m])),
        "yaw_rate_ref": float(np.mean(np.asarray(tr.r_ref[i])[m])),
        "ay": float(np.mean(np.asarray(tr.ay[i])[m])),
        "ay_g": float(np.mean(np.asarray(tr.ay[i])[m]) / G),
        "beta": float(np.mean(np.arctan2(vy, np.maximum(np.abs(vx), 0.5))[m])),
        "speed": float(np.mean(np.hypot(vx, vy)[m])),
    }


def run(out: str, smoke: bool = False, steer_deg: float = 60.0, preset: str = "per22") -> dict:
    """Run the study, write the figures, summary.json and config.toml; returns the summary."""
    import matplotlib.pyplot as plt

    from tvsjax import __version__
    from tvsjax import config as tcfg
    from tvsjax._io import save_figure, write_json, write_text
    from tvsjax.controller import Allocation
    from tvsjax.simulate import Status, simulate_batch

    s = _settings(smoke, steer_deg)
    cfg = tcfg.parse_config(job_document(s, preset), source="per22_constant_velocity_turn")
    job = tcfg.build_job(cfg)
    runs = {}
    timing = {}
    for label, alloc in (("tv", Allocation.DIFFERENTIABLE), ("no_tv", Allocation.EQUAL)):
        sc = dataclasses.replace(job.sim_config, allocation=alloc)
        t0 = time.perf_counter()
        res = simulate_batch(job.scenarios, sc)
        res = jax.device_get((res.trace, res.kpis, res.status))
        timing[f"{label}_s"] = time.perf_counter() - t0
        runs[label] = res

    t1 = s["duration"]
    t0 = t1 - s["steady_window"]
    results = []
    for i, v in enumerate(s["speeds"]):
        row = {"speed": v, "name": job.names[i]}
        for label, (tr, kp, st) in runs.items():
            code = int(st[i])
            flags = [f.name for f in Status if f.value and code & f.value] or ["OK"]
            row[label] = {
                "steady": _steady(tr, i, t0, t1),
                "yaw_rms": float(kp["yaw_rms"][i]),
                "status": {"code": code, "flags": flags},
            }
        results.append(row)

    n = len(s["speeds"])
    ncol = min(n, 4)
    nrow = (n + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False,
                             sharex=True)  # fmt: skip
    for i, v in enumerate(s["speeds"]):
        ax = axes.flat[i]
        for label, colour, name in (("tv", "C0", "TV"), ("no_tv", "C1", "no TV (equal)")):
            tr = runs[label][0]
            ax.plot(tr.t[i], tr.r[i], color=colour, label=name)
        tr = runs["tv"][0]
        ax.plot(tr.t[i], tr.r_ref[i], color="k", ls="--", lw=0.8, label="r_ref (TV)")
        ax.set_title(f"{v:g} m/s", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("yaw rate [rad/s]")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"Constant-velocity turn, steering {steer_deg:g} deg at {s['t_ramp']:g} s")
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "yaw_rate.png"), dpi=110)

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    sp = np.asarray(s["speeds"])
    for label, colour, name in (("tv", "C0", "TV"), ("no_tv", "C1", "no TV (equal)")):
        axes[0].plot(sp, [r[label]["steady"]["yaw_rate"] for r in results], "o-", color=colour,
                     label=name)  # fmt: skip
        axes[1].plot(sp, [r[label]["steady"]["ay"] for r in results], "o-", color=colour,
                     label=name)  # fmt: skip
        axes[2].plot(sp, [r[label]["steady"]["speed"] for r in results], "o-", color=colour,
                     label=name)  # fmt: skip
    axes[2].plot(sp, sp, "k:", lw=0.8, label="target speed")
    axes[0].plot(sp, [r["tv"]["steady"]["yaw_rate_ref"] for r in results], "k--", lw=0.8,
                 label="r_ref (TV)")  # fmt: skip
    axes[0].set(xlabel="speed [m/s]", ylabel="steady yaw rate [rad/s]")
    axes[1].set(xlabel="speed [m/s]", ylabel="steady a_y [m/s^2]")
    axes[2].set(xlabel="target speed [m/s]", ylabel="steady speed [m/s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"Steady state (mean over the last {s['steady_window']:g} s)")
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "steady.png"), dpi=110)

    summary = {
        "experiment": "per22_constant_velocity_turn",
        "tvsjax_version": __version__,
        "backend": jax.default_backend(),
        "smoke": smoke,
        "preset": preset,
        "settings": {
            "speeds_m_s": list(s["speeds"]),
            "steer_deg": steer_deg,
            "t_ramp_s": s["t_ramp"],
            "ramp_time_s": s["ramp_time"],
            "duration_s": s["duration"],
            "steady_window_s": s["steady_window"],
            "allocations": {"tv": "differentiable", "no_tv": "equal"},
        },
        "units": {
            "yaw_rate": "rad/s",
            "yaw_rate_ref": "rad/s",
            "ay": "m/s^2",
            "ay_g": "g",
            "beta": "rad",
            "speed": "m/s",
            "yaw_rms": "rad/s",
        },  # fmt: skip
        "timing_s": timing,
        "results": results,
    }
    write_json(os.path.join(out, "summary.json"), summary)
    write_text(os.path.join(out, "config.toml"), tcfg.dump_config(cfg))
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--smoke", action="store_true", help="2 speeds, 2 s (for the test suite)")
    ap.add_argument("--steer-deg", type=float, default=60.0, help="steering-wheel angle [deg]")
    ap.add_argument("--presets", default="per22",
                    help="comma-separated controller presets (per22, per22_march, tvsjax); with "
                    "more than one, each writes into --out/PRESET. PER's study ran per22_march "
                    "(TVS_SPEC 6); use --steer-deg 180 so that its ceiling binds from 12 m/s")
    args = ap.parse_args(argv)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for preset in presets:
        out = args.out if len(presets) == 1 else os.path.join(args.out, preset)
        summary = run(out, smoke=args.smoke, steer_deg=args.steer_deg, preset=preset)
        _print(summary, out)
    return 0


def _print(summary: dict, out: str) -> None:
    print(f"controller preset: {summary['preset']}")
    print(f"{'target':>6s} | {'TV r [rad/s]':>12s} {'a_y [m/s2]':>10s} {'V [m/s]':>7s} "
          f"{'status':>8s} | {'no-TV r':>8s} {'a_y':>6s} {'V':>6s} {'status':>8s}")  # fmt: skip
    for r in summary["results"]:
        a, b = r["tv"], r["no_tv"]
        sa, sb = a["steady"], b["steady"]
        print(f"{r['speed']:6.1f} | {sa['yaw_rate']:12.3f} {sa['ay']:10.2f} {sa['speed']:7.2f} "
              f"{','.join(a['status']['flags']):>8s} | {sb['yaw_rate']:8.3f} {sb['ay']:6.2f} "
              f"{sb['speed']:6.2f} {','.join(b['status']['flags']):>8s}")  # fmt: skip
    print(f"wrote {out}/summary.json, yaw_rate.png, steady.png, config.toml")


if __name__ == "__main__":
    sys.exit(main())
