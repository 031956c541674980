"""Does the TV car fight itself or chatter? PER's power row against the loss-aware row (issue 10).

Two closed-loop cases, each with the torque vectoring controller under PER's power row
(`per22`, TVS_SPEC 7), under the loss-aware row (battery power T·ω/η driving, T·ω·η
regenerating) evaluated at the measured wheel speeds (`loss_aware_measured`) and at the
free-rolling wheel speeds (`loss_aware`: the `tvsjax` preset, `controller.POWER_SPEEDS`), and
the no-TV car (equal split):

- straight road at 9 m/s, the driver holding the speed (part throttle): mean battery power
  [W] after 0.5 s, the ratio to the no-TV car, and the motor-torque sign changes (|T| > 1e-3 N·m);
- the 6 m/s part-throttle slalom (sine steer 45 deg, 0.5 Hz) with 0.2 % wheel-speed noise:
  mean |ΔT| per motor and controller step [N·m] (`kpis.torque_step_mean`), the number of
  jumps > 2 N·m, and the force gap against the EXACT LP of the same recorded problems
  (`allocator.solve_exact`, kind "lp"): mean and max of (F_LP − F)/F_box [%], with F_box the
  largest force the bounds allow.

Targets (issue 10): battery power <= 1.05x no-TV and no sign change; mean |ΔT| <= 0.25 N·m, no
jump > 2 N·m, force within 0.5 % of the exact LP.

    python3 experiments/allocator_chatter.py --out runs/chatter
    python3 experiments/allocator_chatter.py --out /tmp/chatter --smoke   # 1.5 s runs
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

VARIANTS = {"per22": ("per22", "measured"), "loss_aware_measured": ("loss_aware", "measured"),
            "loss_aware": ("loss_aware", "free_rolling")}
"""Variant name -> (controller.power_row, controller.power_speed)."""


def _run(man, duration, variant, allocation, noise=(0.0, 0.0, 0.0, 0.0), weight=0.01,
         record=False):
    from tvsjax import simulate as sim
    from tvsjax.allocator import AllocatorConfig
    from tvsjax.controller import ControllerParams

    sc = sim.Scenario.default(man)
    row, speed = VARIANTS[variant]
    sc = eqx.tree_at(lambda s: s.controller, sc,
                     ControllerParams.per22(power_row=row, power_speed=speed))
    cfg = sim.SimConfig(duration=duration, allocation=allocation, noise=noise,
                        record_allocation=record, allocator=AllocatorConfig(weight=weight))
    return sim.simulate_batch(sim.stack_scenarios([sc]), cfg)


def straight(duration):
    from tvsjax import manoeuvres as man
    from tvsjax.controller import Allocation

    m = man.constant_velocity_turn(9.0, steer_deg=0.0, t_ramp=duration, duration=duration)
    out = {}
    base = _run(m, duration, "per22", Allocation.EQUAL)
    t = np.asarray(base.trace.t[0])
    keep = t > 0.5
    p_base = float(np.mean(np.asarray(base.trace.power[0])[keep]))
    out["no_tv"] = {"battery_power_w": p_base}
    for row in VARIANTS:
        r = _run(m, duration, row, Allocation.DIFFERENTIABLE)
        tq = np.asarray(r.trace.torque[0])[keep]
        sgn = np.sign(np.where(np.abs(tq) > 1e-3, tq, 0.0))
        changes = int(np.sum((sgn[1:] * sgn[:-1]) < 0))
        p = float(np.mean(np.asarray(r.trace.power[0])[keep]))
        out[row] = {"battery_power_w": p, "ratio_to_no_tv": p / p_base,
                    "torque_sign_changes": changes}
    return out


def slalom(duration, weight):
    from tvsjax import allocator as al
    from tvsjax import manoeuvres as man
    from tvsjax.controller import Allocation

    m = man.sine_steer(6.0, steer_deg=45.0, freq=0.5, t_start=0.5, duration=duration)
    wheel_noise = 0.002 * 6.0 / 0.2228169  # 0.2 % of the wheel speed at 6 m/s [rad/s]
    noise = (0.0, 0.0, wheel_noise, 0.0)
    out = {}
    for row in VARIANTS:
        r = _run(m, duration, row, Allocation.DIFFERENTIABLE, noise=noise, weight=weight,
                 record=True)
        tq = np.asarray(r.trace.torque[0])
        dt = np.abs(np.diff(tq, axis=0))
        probs = jax.tree.map(lambda a: np.asarray(a[0]), r.problems)
        ex = al.solve_exact(probs, kind="lp")
        c = np.asarray(probs.c_t2f)
        f = np.einsum("bi,bi->b", c, tq)
        box = np.sum(c * np.maximum(np.abs(probs.lb), np.abs(probs.ub)), axis=1)
        gap = 100 * (np.asarray(probs.direction) * (ex.force - f)) / np.maximum(box, 1.0)
        ok = ex.found
        out[row] = {"mean_abs_dT_nm": float(np.mean(dt)), "jumps_over_2nm": int(np.sum(dt > 2)),
                    "max_abs_dT_nm": float(np.max(dt)),
                    "force_gap_mean_pct_of_box": float(np.mean(gap[ok])),
                    "force_gap_max_pct_of_box": float(np.max(gap[ok])),
                    "kpi_torque_step_mean": float(r.kpis["torque_step_mean"][0])}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/chatter")
    p.add_argument("--smoke", action="store_true", help="1.5 s runs (pipeline check)")
    p.add_argument("--weight", type=float, default=0.01, help="allocator regularisation ε")
    a = p.parse_args(argv)
    duration = 1.5 if a.smoke else 4.0
    t0 = time.perf_counter()
    res = {"smoke": a.smoke, "duration_s": duration, "weight": a.weight,
           "straight_9ms": straight(duration), "slalom_6ms_noisy": slalom(duration, a.weight),
           "device": str(jax.devices()[0]), "seconds": None}
    res["seconds"] = time.perf_counter() - t0
    os.makedirs(a.out, exist_ok=True)
    from tvsjax._io import write_json

    write_json(os.path.join(a.out, "summary.json"), res)
    json.dump(res, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    jnp.zeros(())
    sys.exit(main())
