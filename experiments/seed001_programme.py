"""Seed 001's test programme on the PER22 car: every procedure simulated in one batch, its
criteria computed from the trace (`tvsjax.criteria`), the table printed and written.

    PYTHONPATH=$PWD python3 experiments/seed001_programme.py [--smoke] [--out DIR] [--x64]

Procedures (seed section 4.1): ramp steer (4.1.6; cornering stiffness, slip curve, understeer
gradient), constant radius 30 m with a speed sweep (4.1.4), constant steer with increasing
speed (4.1.5, 1.67 km/h per s), step steer and sine step (4.1.2; ISO 7401 response), impulse
steer (4.1.3; responsiveness), full brake (4.1.7; friction), split-μ with and without
steer-back (4.1.1), sine with dwell and fishhook (FMVSS 126 metrics). The car runs its TV
controller (the default scenario); `--no-tv` uses the equal torque split instead.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import numpy as np


def programme(smoke: bool):
    from tvsjax import manoeuvres as man

    s = 0.5 if smoke else 1.0  # smoke: shorter runs, same procedures
    return [
        (
            "ramp_steer",
            "ramp_steer",
            dict(speed=15.0, rate_deg_s=20.0, t_start=1.0, duration=8.0 * s + 1.0),
        ),
        (
            "constant_radius_30m",
            "constant_radius",
            dict(radius=30.0, v_start=5.0, v_end=14.0, duration=40.0 * s),
        ),
        (
            "constant_steer_incr_speed",
            "constant_steer_increasing_speed",
            dict(steer_deg=45.0, v_start=5.0, accel=0.46, duration=30.0 * s),
        ),
        ("step_steer", "step_steer", dict(speed=15.0, steer_deg=30.0, t_step=1.0, duration=4.0)),
        (
            "sine_step",
            "sine_step",
            dict(speed=15.0, steer_deg=30.0, rate_deg_s=180.0, t_start=1.0, duration=4.0),
        ),
        (
            "impulse_steer",
            "impulse_steer",
            dict(speed=15.0, steer_deg=90.0, rise=0.2, t_start=1.0, duration=4.0),
        ),
        ("full_brake", "braking", dict(speed=19.4, t_brake=1.0, duration=4.0)),
        (
            "split_mu_steerback",
            "split_mu_braking",
            dict(speed=19.4, mu_low=0.45, t_brake=1.0, duration=4.0),
        ),
        (
            "split_mu_no_steerback",
            "split_mu_braking_no_steerback",
            dict(speed=19.4, mu_low=0.45, t_brake=1.0, duration=4.0),
        ),
        (
            "sine_with_dwell",
            "sine_with_dwell",
            dict(speed=15.0, steer_deg=60.0, t_start=1.0, duration=6.0),
        ),
        ("fishhook", "fishhook", dict(speed=15.0, steer_deg=60.0, t_start=1.0, duration=7.0)),
    ], man


def run(smoke: bool, tv: bool = True) -> dict:
    from tvsjax import criteria as C
    from tvsjax import simulate as sim
    from tvsjax.controller import Allocation

    progs, man = programme(smoke)
    ms = [man.from_spec(kind, **args) for _, kind, args in progs]
    dur = max(float(m.duration) for m in ms)
    scs = sim.stack_scenarios([sim.Scenario.default(m) for m in ms])
    cfg = sim.SimConfig(
        duration=dur, allocation=Allocation.DIFFERENTIABLE if tv else Allocation.EQUAL
    )
    t0 = time.perf_counter()
    res = jax.block_until_ready(sim.simulate_batch(scs, cfg))
    t_sim = time.perf_counter() - t0
    car = C.Car.from_plant()
    rows = {}
    status = np.asarray(res.status)
    for i, ((name, kind, args), m) in enumerate(zip(progs, ms, strict=True)):
        tr = jax.tree.map(lambda a, i=i: np.asarray(a[i]), res.trace)
        log = C.from_trace(tr, t_end=float(m.duration))
        crit = C.evaluate(log, kind, car, t_event=float(m.t_event))
        rows[name] = dict(kind=kind, args=args, status=int(status[i]), criteria=crit)
    return dict(sim_s=t_sim, duration=dur, backend=jax.default_backend(), tv=tv, runs=rows)


def closed_form_K(car_tire_fz=None) -> dict:
    """Linear single-track understeer gradient of the passive PER22 car from its tire model:
    axle stiffness C = 2·R'(0)·C(F_z,static) (TVS_SPEC 4: R'(0) = ab + cd scales the small-slip
    slope), K = (m/L)(l_r/C_f − l_f/C_r)."""
    from tvsjax import tire
    from tvsjax.dynamics import PlantParams

    p = PlantParams.per22()
    lf, lr = float(p.geometry.lf), float(p.geometry.lr)
    wb = lf + lr
    m, g = float(p.mass), float(p.g)
    a, b, c, d = (float(x) for x in p.tire.r_coef)
    r0 = a * b + c * d
    fzf, fzr = m * g * lr / wb / 2, m * g * lf / wb / 2
    cf = 2 * r0 * float(tire.cornering_stiffness(p.tire, fzf))
    cr = 2 * r0 * float(tire.cornering_stiffness(p.tire, fzr))
    k = m / wb * (lr / cf - lf / cr)
    return dict(C_front=cf, C_rear=cr, K=k, K_deg_per_g=math.degrees(k) * g)


def print_table(out: dict) -> None:
    from tvsjax.criteria.metrics import UNITS

    n, dur, sim_s = len(out["runs"]), out["duration"], out["sim_s"]
    print(
        f"simulated {n} procedures ({dur:.0f} s) in {sim_s:.1f} s on {out['backend']} "
        f"(incl. compilation), TV={out['tv']}"
    )
    print(f"{'procedure':28s} {'criterion':28s} {'key':22s} {'value':>12s}  unit")
    for name, row in out["runs"].items():
        flag = "" if row["status"] == 0 else f"  [status {row['status']}]"
        for crit, vals in row["criteria"].items():
            for k, v in vals.items():
                print(f"{name:28s} {crit:28s} {k:22s} {v:12.5g}  {UNITS.get(k, '')}{flag}")
                flag = ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="short runs (for the test suite)")
    ap.add_argument("--no-tv", action="store_true", help="equal torque split instead of TV")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write criteria.json here")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    out = run(args.smoke, tv=not args.no_tv)
    out["closed_form_passive"] = closed_form_K()
    print_table(out)
    cf = out["closed_form_passive"]
    print(
        f"closed form (passive car, static loads, tire model): C_f = {cf['C_front']:.0f} N/rad, "
        f"C_r = {cf['C_rear']:.0f} N/rad, K = {cf['K_deg_per_g']:.3f} deg/g"
    )
    if args.out is not None:
        from tvsjax._io import write_json

        write_json(args.out / "seed001_programme.json", out)
        print(f"wrote {args.out / 'seed001_programme.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
