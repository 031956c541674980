"""Gradients at the limit: AD vs central differences of the discrete closed-loop map, float64.

Issue 12: against float32 central differences, AD gradients of yaw_rms agreed on smooth
tracking cases but differed by 35–99 % on saturated high-speed ramp/turn cases. Is that FD
noise or a wrong derivative at a clip? This script settles it in float64 on cases where each
clip of the loop is active:

- `rmax_clip`: ramp steer at 25 m/s to 120° with the yaw-rate limit r_max lowered to 0.4 rad/s,
  so r_ref = clip(r_des, ±r_max) saturates (TVS_SPEC 6);
- `antiwindup`: 90° step steer at 20 m/s on μ 0.45: the tires saturate and the PI output u is
  clamped to the achievable [a⁻, a⁺] (anti-windup, TVS_SPEC 6);
- `slip_limit`: full-pedal acceleration from 3 m/s on μ 0.35 in a 30° turn: the motor upper
  bound is the slip limit T_SL (TVS_SPEC 7);
- `motor_limits`: full pedal at 24 m/s with a 40° step steer: power and RPM limits (TVS_SPEC 7)
  and the plant's motor clip are active;
- `smooth`: 20° sine steer at 10 m/s (no clip active; the control case).

Each parameter enters as p = p0·(1 + θ) (θ = 0 is the base), so every derivative is per unit
relative change. For each case and parameter: the AD gradient (reverse mode through the whole
loop), central differences (f(θ+h) − f(θ−h))/2h for h = 1e-1 … 1e-8, the one-sided differences
at h = 1e-6, and, for each central pair, the number of controller steps whose active set
differs between θ+h and θ−h (r_ref clipped, a torque at its lower or upper bound). The same
central differences in float32 (h = 1e-3, 1e-2) reproduce the issue's disagreement.

    python3 experiments/gradient_limit_study.py --out runs/grad_limit     # 2 s cases
    python3 experiments/gradient_limit_study.py --smoke --out /tmp/gl     # 0.6 s, 2 cases

Writes summary.json (the table, and per case/parameter the best FD agreement and its h) and
prints the table.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import manoeuvres as man
from tvsjax import params
from tvsjax import simulate as sim
from tvsjax.devices import take_rows

PARAMS = (
    "controller.p_gain",
    "controller.i_gain",
    "controller.t_gain",
    "controller.yaw_rmax",
    "controller.ku",
    "controller.mu_factor_x",
    "controller.t_max",
    "plant.t_max",
)
"""Parameters perturbed (relative change θ, p = p0·(1 + θ))."""

KPI_OF = {"yaw_rms": 0, "exit_speed": 1, "beta_peak": 2}
H_CENTRAL = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
H_F32 = (1e-2, 1e-3)
H_ONE_SIDED = 1e-6


def cases(duration: float) -> dict:
    """name -> (manoeuvre, {parameter: value} overrides, KPI)."""
    d = duration
    return {
        "rmax_clip": (
            man.ramp_steer(25.0, rate_deg_s=120.0 / max(d - 0.1, 0.1), t_start=0.1,
                           duration=d, max_deg=120.0),
            {"controller.yaw_rmax": np.full(10, 0.4)},
            "yaw_rms",
        ),
        "antiwindup": (
            man.step_steer(20.0, steer_deg=90.0, t_step=0.1, step_time=0.1, duration=d),
            {"plant.mu_road": 0.45},
            "yaw_rms",
        ),
        "slip_limit": (
            man.make(duration=d, v0=3.0, steer=((0.0, 0.1, 0.3), (0.0, 0.0, math.radians(30.0))),
                     pedal=((0.0,), (1.0,), (1.0,)), t_event=0.1),
            {"plant.mu_road": 0.35},
            "exit_speed",
        ),
        "motor_limits": (
            man.make(duration=d, v0=24.0, steer=((0.0, 0.1, 0.25), (0.0, 0.0, math.radians(40.0))),
                     pedal=((0.0,), (1.0,), (1.0,)), t_event=0.1),
            {},
            "yaw_rms",
        ),
        "smooth": (
            man.sine_steer(10.0, steer_deg=20.0, freq=1.0, cycles=1, t_start=0.1, duration=d),
            {},
            "yaw_rms",
        ),
    }


def _scenarios(cs: dict) -> tuple[sim.Scenario, np.ndarray]:
    scs, kpi = [], []
    for m, over, k in cs.values():
        sc = sim.Scenario.default(m)
        for name, v in over.items():
            sc = params.set(sc, name, v)
        scs.append(sc)
        kpi.append(KPI_OF[k])
    return sim.stack_scenarios(scs), np.asarray(kpi)


def _perturb(sc, theta):
    for i, name in enumerate(PARAMS):
        sc = params.set(sc, name, params.get(sc, name) * (1.0 + theta[i]))
    return sc


def _loss_and_trace(sc, theta, kpi, config):
    res = sim.simulate(_perturb(sc, theta), config)
    vals = jnp.stack([res.kpis["yaw_rms"], res.kpis["exit_speed"], res.kpis["beta_peak"]])
    tr = res.trace
    clip_r = jnp.abs(tr.r_ref) < jnp.abs(tr.r_des) * (1.0 - 1e-9)
    tol = 1e-7 * jnp.maximum(1.0, jnp.abs(tr.ub))
    at_ub = jnp.abs(tr.torque - tr.ub) <= tol
    at_lb = jnp.abs(tr.torque - tr.lb) <= tol
    active = jnp.concatenate([clip_r[:, None], at_ub, at_lb], axis=1)
    return vals[kpi], active


def make_functions(config: sim.SimConfig):
    """(grad_fn(batch, kpi) -> (N, P), value_fn(batch, theta (N, P), kpi) -> (loss, active))."""

    def loss(theta, sc, kpi):
        return _loss_and_trace(sc, theta, kpi, config)[0]

    grad_fn = jax.jit(jax.vmap(lambda sc, k: jax.grad(loss)(jnp.zeros(len(PARAMS)), sc, k)))
    value_fn = jax.jit(jax.vmap(lambda sc, th, k: _loss_and_trace(sc, th, k, config)))
    return grad_fn, value_fn


def _fd_plan(n_cases: int, hs) -> list[tuple[int, int, float]]:
    """(case, parameter, signed step) for every central pair, plus θ = 0 per case."""
    plan = [(c, 0, 0.0) for c in range(n_cases)]
    for c in range(n_cases):
        for p in range(len(PARAMS)):
            for h in hs:
                plan += [(c, p, h), (c, p, -h)]
    return plan


def _evaluate_plan(value_fn, batch, kpi, plan, chunk=64):
    losses, actives = [], []
    for s in range(0, len(plan), chunk):
        part = plan[s : s + chunk]
        m = len(part)
        part = part + [part[0]] * (chunk - m)
        idx = [c for c, _, _ in part]
        th = np.zeros((chunk, len(PARAMS)))
        for i, (_, p, h) in enumerate(part):
            th[i, p] = h
        lv, act = value_fn(take_rows(batch, idx), jnp.asarray(th), jnp.asarray(kpi[idx]))
        losses.append(np.asarray(lv)[:m])
        actives.append(np.asarray(act)[:m])
    return np.concatenate(losses), np.concatenate(actives)


def study(duration: float, names=None, log=print) -> dict:
    """Run the study (float64 must be enabled by the caller for the main table)."""
    cs = cases(duration)
    if names is not None:
        cs = {k: cs[k] for k in names}
    config = sim.SimConfig(duration=duration)
    batch, kpi = _scenarios(cs)
    t0 = time.time()
    grad_fn, value_fn = make_functions(config)
    ad = np.asarray(grad_fn(batch, jnp.asarray(kpi)))
    log(f"AD gradients: {time.time() - t0:.0f} s")
    hs = tuple(H_CENTRAL) + (H_ONE_SIDED,)
    plan = _fd_plan(len(cs), sorted(set(hs), reverse=True))
    losses, actives = _evaluate_plan(value_fn, batch, kpi, plan)
    log(f"FD evaluations ({len(plan)} runs): {time.time() - t0:.0f} s")
    lookup = {key: i for i, key in enumerate(plan)}
    rows = []
    for ci, cname in enumerate(cs):
        f0 = losses[lookup[(ci, 0, 0.0)]]
        for p, pname in enumerate(PARAMS):
            g = float(ad[ci, p])
            central = {}
            for h in H_CENTRAL:
                ip, im = lookup[(ci, p, h)], lookup[(ci, p, -h)]
                fd = float((losses[ip] - losses[im]) / (2 * h))
                switches = int(np.sum(np.any(actives[ip] != actives[im], axis=1)))
                central[h] = (fd, switches)
            ip, im = lookup[(ci, p, H_ONE_SIDED)], lookup[(ci, p, -H_ONE_SIDED)]
            fwd = float((losses[ip] - f0) / H_ONE_SIDED)
            bwd = float((f0 - losses[im]) / H_ONE_SIDED)
            scale = max(abs(g), 1e-12)
            errs = {h: abs(fd - g) / scale for h, (fd, _) in central.items()}
            best_h = min(errs, key=errs.get)
            rows.append(
                {
                    "case": cname,
                    "param": pname,
                    "kpi": cs[cname][2],
                    "loss": float(f0),
                    "ad": g,
                    "central": {f"{h:.0e}": {"fd": fd, "switches": sw, "rel_err": errs[h]}
                                for h, (fd, sw) in central.items()},
                    "forward_1e-6": fwd,
                    "backward_1e-6": bwd,
                    "best_h": best_h,
                    "best_rel_err": errs[best_h],
                    "switch_free_h": [f"{h:.0e}" for h, (_, sw) in central.items() if sw == 0],
                }
            )
    return {"duration_s": duration, "cases": list(cs), "params": list(PARAMS), "rows": rows,
            "seconds": time.time() - t0}


def float32_fd(duration: float, names=None) -> dict:
    """Central differences in float32 (the issue's measurement), per case/param/h."""
    cs = cases(duration)
    if names is not None:
        cs = {k: cs[k] for k in names}
    batch, kpi = _scenarios(cs)
    _, value_fn = make_functions(sim.SimConfig(duration=duration))
    plan = _fd_plan(len(cs), H_F32)
    losses, _ = _evaluate_plan(value_fn, batch, kpi, plan)
    lookup = {key: i for i, key in enumerate(plan)}
    out = {}
    for ci, cname in enumerate(cs):
        for p, pname in enumerate(PARAMS):
            out[f"{cname}/{pname}"] = {
                f"{h:.0e}": float((losses[lookup[(ci, p, h)]] - losses[lookup[(ci, p, -h)]])
                                  / (2 * h))
                for h in H_F32
            }
    return out


def _table(summary: dict) -> str:
    lines = [f"{'case':13s} {'parameter':24s} {'AD':>11s} {'FD best':>11s} {'h':>6s} "
             f"{'rel.err':>8s} {'fwd-bwd':>9s} {'f32 FD 1e-3':>11s} {'f32 err':>8s} switch-free h"]
    for r in summary["rows"]:
        best = r["central"][f"{r['best_h']:.0e}"]["fd"]
        f32 = summary.get("float32_fd", {}).get(f"{r['case']}/{r['param']}", {}).get("1e-03")
        if f32 is None:
            f32 = f32e = float("nan")
        else:
            f32e = abs(f32 - r["ad"]) / max(abs(r["ad"]), 1e-12)
        kink = abs(r["forward_1e-6"] - r["backward_1e-6"])
        lines.append(
            f"{r['case']:13s} {r['param']:24s} {r['ad']:11.4e} {best:11.4e} {r['best_h']:6.0e} "
            f"{r['best_rel_err']:8.1e} {kink:9.1e} {f32:11.4e} "
            f"{f32e:8.1e} {','.join(r['switch_free_h'])}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--smoke", action="store_true", help="0.6 s, cases smooth and antiwindup")
    ap.add_argument("--no-float32", action="store_true", help="skip the float32 comparison")
    a = ap.parse_args(argv)
    names = ["smooth", "antiwindup"] if a.smoke else None
    dur = 0.6 if a.smoke else a.duration
    if dur <= 0:
        print("error: --duration must be > 0", file=sys.stderr)
        return 2
    with jax.enable_x64(True):
        summary = study(dur, names)
    if not a.no_float32:
        summary["float32_fd"] = float32_fd(dur, names)
    summary["smoke"] = a.smoke
    from tvsjax._io import write_json

    a.out.mkdir(parents=True, exist_ok=True)
    write_json(a.out / "summary.json", summary)
    print(_table(summary))
    print(f"wrote {a.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

