"""Lap time and energy on a closed circuit: no TV, PER22, the `tvsjax` preset and (optionally)
a tuned controller (issue 10: performance at the limit along a closed path).

Each car drives `--laps` of the circuit (`--centreline FILE`, default the built-in 274 m
autocross-like lap of `tvsjax.circuits`) with the path-following driver at each constant target
speed of `--speeds`; the TV controllers run with the EXACT allocator (the controller as it runs
on the car). Reported per run: `path_time` (the lap time) [s], battery `energy` [kJ], the
largest distance from the centre line `path_error` [m], `speed_error` [m/s], `ay_peak` [m/s²]
and the status flags.

    python3 experiments/track_lap.py --out runs/track_lap [--speeds 9 11 12.5] \
        [--result runs/tune/result.json]
    python3 experiments/track_lap.py --out /tmp/track --smoke     # a quarter lap, one speed
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv=None) -> int:
    import equinox as eqx
    import numpy as np

    from tvsjax import export
    from tvsjax import manoeuvres as man
    from tvsjax import simulate as sim
    from tvsjax._io import write_json
    from tvsjax.controller import Allocation, ControllerParams

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/track_lap")
    p.add_argument("--speeds", type=float, nargs="+", default=[9.0, 11.0, 12.5])
    p.add_argument("--laps", type=float, default=1.0)
    p.add_argument("--centreline", default="", help="x,y file [m]; default: the built-in lap")
    p.add_argument("--result", default=None, help="a tuning run's result.json (tuned variant)")
    p.add_argument("--smoke", action="store_true")
    a = p.parse_args(argv)
    speeds, laps = ([11.0], 0.25) if a.smoke else (a.speeds, a.laps)
    variants = {"no_tv": (ControllerParams.per22(), Allocation.EQUAL),
                "per22": (ControllerParams.per22(), Allocation.EXACT),
                "tvsjax": (ControllerParams.preset("tvsjax"), Allocation.EXACT)}
    if a.result:
        with open(a.result, encoding="utf-8") as fh:
            res = json.load(fh)
        variants["tuned"] = (export.controller_from_result(res, source=a.result),
                             Allocation.EXACT)
    mans = [man.track(speed=v, centreline=a.centreline, laps=laps) for v in speeds]
    duration = max(float(m.duration) for m in mans)
    t0 = time.perf_counter()
    rows = []
    for label, (cp, alloc) in variants.items():
        cp = jax_float32(cp)
        scs = [eqx.tree_at(lambda s: s.controller, sim.Scenario.default(m), cp) for m in mans]
        r = sim.simulate_batch(sim.stack_scenarios(scs),
                               sim.SimConfig(duration=duration, allocation=alloc))
        for i, v in enumerate(speeds):
            k = {n: float(np.asarray(r.kpis[n][i])) for n in
                 ("path_time", "energy", "path_error", "speed_error", "ay_peak")}
            rows.append({"variant": label, "speed": v, **k, "energy_kj": k["energy"] / 1e3,
                         "status": "|".join(f.name for f in sim.Status
                                            if f and int(r.status[i]) & f) or "OK"})
    print(f"{'variant':8s} {'speed':>6s} {'lap_s':>8s} {'energy_kJ':>10s} {'path_err':>9s} "
          f"{'ay_peak':>8s}  status")
    for row in rows:
        print(f"{row['variant']:8s} {row['speed']:6.1f} {row['path_time']:8.2f} "
              f"{row['energy_kj']:10.1f} {row['path_error']:9.2f} {row['ay_peak']:8.2f}  "
              f"{row['status']}")
    os.makedirs(a.out, exist_ok=True)
    write_json(os.path.join(a.out, "summary.json"),
               {"smoke": a.smoke, "laps": laps, "centreline": a.centreline or "builtin",
                "rows": rows, "seconds": time.perf_counter() - t0})
    return 0


def jax_float32(cp):
    """A float64 controller from a result file as the simulation's float32 (the default)."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(float)), cp)


if __name__ == "__main__":
    sys.exit(main())
