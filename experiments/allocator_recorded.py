"""Allocator parity on problems recorded from closed-loop runs (issue 3, the recorded set).

Simulates a mix of manoeuvres with the PER22 car and the TV controller
(`SimConfig(record_allocation=True)`), collects every controller step's allocation problem,
draws up to `--n` of them and runs the same parity checks as `allocator_report.py` (the
differentiable allocator against the exact regularised QP and the exact LP, in float32 and
float64).

    python3 experiments/allocator_recorded.py --out runs/allocator_recorded [--n 10000] [--smoke]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import manoeuvres as man
from tvsjax import simulate as sim
from tvsjax._io import write_json

HERE = pathlib.Path(__file__).resolve().parent


def _report_module():
    spec = importlib.util.spec_from_file_location("allocator_report", HERE / "allocator_report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def manoeuvre_mix(duration):
    ms = [
        man.constant_velocity_turn(v, 60.0, t_ramp=0.5, duration=duration)
        for v in (6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 25.0)
    ]
    ms += [
        man.step_steer(12.0, 45.0, t_step=0.5, duration=duration),
        man.sine_with_dwell(15.0, 60.0, t_start=0.5, duration=duration),
        man.impulse_steer(10.0, 90.0, t_start=0.5, duration=duration),
        man.skidpad(11.0, duration=duration),
        man.double_lane_change(14.0, duration=duration),
        man.acceleration(duration=duration),
        man.braking(20.0, t_brake=0.5, duration=duration),
        man.split_mu_braking(20.0, t_brake=0.5, duration=duration),
        man.ramp_steer(12.0, rate_deg_s=40.0, t_start=0.5, duration=duration),
    ]
    return ms


def record(duration):
    ms = manoeuvre_mix(duration)
    sc = sim.stack_scenarios([sim.Scenario.default(m) for m in ms])
    res = sim.simulate_batch(sc, sim.SimConfig(duration=duration, record_allocation=True))
    probs = jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + a.shape[2:]), res.problems)
    return probs, len(ms)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/allocator_recorded")
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args(argv)
    if args.smoke:
        args.n, args.duration = 200, 0.6
    rep_mod = _report_module()
    from tvsjax.allocator import AllocatorConfig

    probs, n_runs = record(args.duration)
    total = int(probs.lb.shape[0])
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(total, size=min(args.n, total), replace=False))
    probs = jax.tree.map(lambda a: a[idx], probs)
    names = np.asarray(["recorded"] * len(idx))
    out = {
        "runs": n_runs,
        "duration_s": args.duration,
        "recorded_total": total,
        "sampled": int(len(idx)),
    }
    cfg = AllocatorConfig()
    p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), probs)
    r32 = rep_mod.parity(p32, names, cfg, "float32")
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), probs)
        r64 = rep_mod.parity(p64, names, cfg, "float64")
    for r in (r32, r64):
        r.pop("_err", None)
        r.pop("_gap_rel", None)
    out["float32"], out["float64"] = r32, r64
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "allocator_recorded.json"), out)
    for r in (r32, r64):
        q, lp = r["vs_exact_qp"], r["vs_exact_lp"]
        yres = lp["max_yaw_residual_where_lp_meets_equality_rad_s2"]
        print(
            f"{r['dtype']}: {r['n']} recorded problems: max |T - T_QP| "
            f"{q['max_torque_err_Nm']:.2e} N·m, LP gap {100 * lp['max_gap_rel_box_force']:.3f} % "
            f"of box force, yaw residual {yres:.2e}"
            f", bounds {r['max_bound_violation_Nm']:.1e} N·m, power "
            f"{r['max_power_violation_W']:.2f} W, non-finite {r['non_finite_values']}"
        )
    return out


if __name__ == "__main__":
    main()
