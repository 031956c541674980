"""UKF validation (seed 001 A.1–A.2): β and F_y estimation error against the plant's truth.

    PYTHONPATH=$PWD python3 experiments/seed001_ukf.py [--smoke] [--out DIR] [--seeds N]

The PER22 car is simulated (TV controller) on the standard manoeuvres, including a standstill
phase and straight driving; each trace becomes a log with sensor noise
(`criteria.channels.SENSOR_STD`: v_x 0.05 m/s, r 0.005 rad/s, a_x, a_y 0.1 m/s², SWA 0.002 rad,
N noise seeds per run); the batched UKF (`UKFConfig.per22()`) filters every log; printed per
manoeuvre: RMS and max |β error| [deg], RMS of the per-wheel F_y error [N] (front and rear
axle sums), and whether everything stayed finite. Errors are taken after the first 0.5 s
(filter convergence).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import numpy as np


def manoeuvres(smoke: bool):
    from tvsjax import manoeuvres as man

    d = 3.0 if smoke else 6.0
    return [
        ("standstill", man.make(duration=d, v0=0.0)),
        ("straight_15", man.make(duration=d, v0=15.0)),
        ("step_steer", man.step_steer(15.0, steer_deg=30.0, t_step=1.0, duration=d)),
        ("ramp_steer", man.ramp_steer(15.0, rate_deg_s=20.0, t_start=1.0, duration=d)),
        ("sine_with_dwell", man.sine_with_dwell(15.0, steer_deg=45.0, duration=d)),
        ("impulse_steer", man.impulse_steer(15.0, steer_deg=90.0, duration=d)),
        ("braking", man.braking(15.0, t_brake=1.0, duration=d)),
        ("acceleration", man.acceleration(duration=d)),
        ("double_lane_change", man.double_lane_change(15.0, duration=d)),
    ]


def run(smoke: bool, seeds: int = 2) -> dict:
    from tvsjax import simulate as sim
    from tvsjax.criteria import channels as ch
    from tvsjax.criteria.report import ukf_inputs
    from tvsjax.estimation import ukf

    ms = manoeuvres(smoke)
    dur = max(float(m.duration) for _, m in ms)
    scs = sim.stack_scenarios([sim.Scenario.default(m) for _, m in ms])
    t0 = time.perf_counter()
    res = jax.block_until_ready(sim.simulate_batch(scs, sim.SimConfig(duration=dur)))
    t_sim = time.perf_counter() - t0
    logs, truth = [], []
    for i in range(len(ms)):
        tr = jax.tree.map(lambda a, i=i: np.asarray(a[i]), res.trace)
        lg = ch.from_trace(tr)
        for s in range(seeds):
            logs.append(ch.add_sensor_noise(lg, jax.random.key(1000 * i + s)))
            truth.append(tr)
    batch = ch.pad(logs)
    cfg = ukf.UKFConfig.per22()
    inp = jax.vmap(ukf_inputs)(batch)
    t1 = time.perf_counter()
    est = jax.block_until_ready(ukf.run_batch(cfg, inp))
    t_ukf = time.perf_counter() - t1
    rows = {}
    for i, (name, _) in enumerate(ms):
        eb, ef, er, finite = [], [], [], True
        for s in range(seeds):
            j = i * seeds + s
            tr = truth[j]
            keep = tr.t >= 0.5
            beta = np.arctan2(tr.vy, np.maximum(np.abs(tr.vx), 0.5))
            x = np.asarray(est.x[j])
            finite &= bool(np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(est.var[j]))))
            eb.append((x[:, 2] - beta)[keep])
            fy = np.asarray(tr.fy)
            ef.append((x[:, 3:5].sum(1) - fy[:, :2].sum(1))[keep])
            er.append((x[:, 5:7].sum(1) - fy[:, 2:].sum(1))[keep])
        eb, ef, er = (np.concatenate(a) for a in (eb, ef, er))
        rows[name] = dict(
            beta_rms_deg=math.degrees(float(np.sqrt(np.mean(eb**2)))),
            beta_max_deg=math.degrees(float(np.max(np.abs(eb)))),
            fy_front_rms=float(np.sqrt(np.mean(ef**2))),
            fy_front_max=float(np.max(np.abs(ef))),
            fy_rear_rms=float(np.sqrt(np.mean(er**2))),
            fy_rear_max=float(np.max(np.abs(er))),
            beta_true_max_deg=math.degrees(
                float(
                    np.max(
                        np.abs(
                            np.arctan2(
                                truth[i * seeds].vy, np.maximum(np.abs(truth[i * seeds].vx), 0.5)
                            )
                        )
                    )
                )
            ),
            finite=finite,
        )
    return dict(
        sim_s=t_sim,
        ukf_s=t_ukf,
        n_logs=len(logs),
        seeds=seeds,
        duration=dur,
        backend=jax.default_backend(),
        noise=ch.SENSOR_STD,
        rows=rows,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--seeds", type=int, default=2, help="noise realisations per manoeuvre")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    out = run(args.smoke, args.seeds)
    print(
        f"{out['n_logs']} noisy logs of {out['duration']:.0f} s; simulation "
        f"{out['sim_s']:.1f} s, UKF {out['ukf_s']:.1f} s (both incl. compilation) on "
        f"{out['backend']}"
    )
    hdr = (
        "manoeuvre",
        "beta RMS",
        "beta max",
        "|beta| true",
        "Fyf RMS",
        "Fyf max",
        "Fyr RMS",
        "Fyr max",
        "finite",
    )
    print(f"{hdr[0]:20s}" + "".join(f"{h:>12s}" for h in hdr[1:]))
    print(f"{'':20s}" + "".join(f"{u:>12s}" for u in ("deg", "deg", "deg", "N", "N", "N", "N", "")))
    for name, r in out["rows"].items():
        print(
            f"{name:20s}{r['beta_rms_deg']:12.3f}{r['beta_max_deg']:12.3f}"
            f"{r['beta_true_max_deg']:12.3f}{r['fy_front_rms']:12.1f}{r['fy_front_max']:12.1f}"
            f"{r['fy_rear_rms']:12.1f}{r['fy_rear_max']:12.1f}"
            f"{str(r['finite']):>12s}"
        )
    if args.out is not None:
        from tvsjax._io import write_json

        write_json(args.out / "seed001_ukf.json", out)
    return 0 if all(r["finite"] for r in out["rows"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
