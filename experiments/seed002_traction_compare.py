"""Seed 002 traction-control concepts compared on the PER22 car (closed loop), slip-min
allocation parity, and a tuning hook for the SRC gains.

    python3 experiments/seed002_traction_compare.py --out runs/seed002_compare [--smoke]
    python3 experiments/seed002_traction_compare.py --parity 2000 --out runs/seed002_parity
    python3 experiments/seed002_traction_compare.py --tune 6 --out runs/seed002_tune
    python3 experiments/seed002_traction_compare.py --grad-check --out runs/seed002_grad

**Comparison** (`tvsjax.traction.loop`: driver → PER controller → traction cap → allocation →
plant, one compiled, vmapped call for every scenario × variant). Scenarios, full pedal for
`--duration` s (3 s):

* `low_mu`: launch from rest, road friction × 0.5 on every wheel;
* `split_mu`: launch from rest, left wheels × 0.3, right × 1.0, path-following driver on a
  straight line (yaw disturbance);
* `mu_step`: launch from rest, dry → wet (× 0.45) at t = 1.5 s (the μ step is the loop's
  per-wheel friction leaf switched at `t_mu_step`; the plant's road surfaces being added
  elsewhere are not needed);
* `corner`: corner exit at the limit: 20 m right-hand circle entered at 10 m/s, full pedal;
* `corner_part`: the same at 40 % pedal (a demand the car can meet: the case where
  slip-min allocation has freedom; at full pedal it gives the same maximal force as PER's LP).

Variants: PER's T_SL limit alone (`none`), SRC, SMC, MFC, MTTE (drive-torque caps into PER's
allocation) and slip-minimisation allocation (`slipmin`), each with PER's yaw controller
(LP with the yaw row) and without (equal split / slip-min with free yaw). Slip-min in the
traction loop uses the closed-loop penalties `SlipMinConfig.closed_loop()` (ρ_F 10, ρ_M 25).

**Main closed loop** (`tvsjax.simulate`, the controller's own allocator mode,
`ControllerParams.allocation_mode`): the same scenarios with PER's controller as it is
(`main_lp`), with slip-min allocation (`main_slipmin`: same yaw target, bounds and power
limits, `SimConfig.slipmin` = `SlipMinConfig.closed_loop()`) and with slip-min and the yaw
equality freed (`main_slipmin_noyaw`: yaw penalty 0, PER's yaw PI still runs but its target
is not enforced). Differences to the traction loop: the μ step is a road patch
(`surface.Surface.mu_step`, friction × 0.45, stiffness kept, as the loop's friction leaf) at
the ground X that the loop's `none` car reaches at 1.5 s, and the slip ratio of the KPIs is
recovered from the plant's SAE slip κ (λ = κ·den/max(V_w, V, ε) with V = v_x − r·y_i,
den = smooth_abs(V, 0.5), steer angles neglected as in the loop's KPI).

KPIs: distance [m] and speed [m/s] at the end; peak slip and RMS of (λ − 0.1) [-] over the
four wheels (λ of seed eq 2.1 from the plant's true wheel and hub speeds, ε = 0.1 m/s), torque
chatter (mean |ΔT| per 15 ms period over the wheels) [N·m], yaw disturbance (peak |r| [rad/s]
and peak |ψ| [deg]; on a straight line the driver's corrections included), final |y| [m],
battery energy [kJ], peak and RMS plant tire utilisation |F|/(μF_z) [-].

**Findings** (full run, 3 s, shared 2-core CPU; table in the issue-15 closing note):
the main-loop slip-min mode reproduces the traction loop's slip-min variants (same KPIs to
the printed digits; the μ step differs, a road patch there). Without PER's yaw controller
slip-min does not spin in the corner (no SPUN_OUT: peak |β| 8.2° at full pedal, 9.1° at 40 %)
but runs wide and off the path at full pedal (path error 10.5 m against 4.3 m with yaw
control); with yaw control through the allocator mode |β| stays at the LP's level (1.7°, 3.4°
against 1.7°, 3.1°). From rest at μ × 0.5 every variant without a slip controller (PER's
T_SL, MFC, slip-min) stays spinning (0.48 m in 3 s): slip-min's capacity belief is the
dry-road μ and at full pedal its demand is PER's maximal force, so it cannot help there.

**Parity** (`--parity N`): N random TVS_SPEC 7 problems (`allocation.cases.random_inputs`)
with random demanded force, μ and loads; `solve_slipmin` (float32) against the same QP solved
exactly with qpsolvers/DAQP (float64), and the regularised z against the exact LP optimum.

**Tuning** (`--tune STEPS`): `tvsjax.traction.tune.tune_src`, optax Adam on ln k_p, ln k_i
of SRC (with PER's yaw controller) on a 3 m/s launch at μ × 0.5, objective −distance after
0.6 s, validated on μ × 0.4 with PER's LP solved exactly (fresh runs).

**Gradient check** (`--grad-check`, float64): AD against central differences from rest and
from 3 m/s. From rest the objective is rough at the FD scale (the earlier AD −6.9e3 vs FD
−2.19 at h = 0.02): FD converges to AD only as h → 1e-8; from 3 m/s they agree for every h
(see `tvsjax.traction.tune`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tvsjax import manoeuvres as M  # noqa: E402
from tvsjax import simulate as S  # noqa: E402
from tvsjax._io import save_figure, write_json  # noqa: E402
from tvsjax._numerics import smooth_abs  # noqa: E402
from tvsjax.allocation.slipmin import SlipMinConfig  # noqa: E402
from tvsjax.surface import Surface  # noqa: E402
from tvsjax.traction import MODES, TractionMode  # noqa: E402
from tvsjax.traction.loop import LoopScenario, run_batch, variant  # noqa: E402

SLIP_TARGET = 0.1
EPS = 0.1
Y_WHEEL = np.array([-0.6, 0.6, -0.6, 0.6])


def _corner_path(radius=20.0, entry=10.0):
    n_in = 20
    xs = np.linspace(0.0, entry, n_in, endpoint=False)
    ys = np.zeros(n_in)
    phi = np.linspace(0.0, 1.5 * np.pi, M.N_PATH - n_in)
    xc = entry + radius * np.sin(phi)
    yc = radius * (1.0 - np.cos(phi))
    return np.r_[xs, xc], np.r_[ys, yc]


def scenarios(duration: float):
    """name -> (manoeuvre, t_mu_step, mu_after)."""
    full = ((0.0,), (1.0,), (1.0,))
    straight = (np.linspace(0, 400, M.N_PATH), np.zeros(M.N_PATH))
    return {
        "low_mu": (M.make(duration=duration, v0=0.0, pedal=full, mu_road=0.5), 1e9, 1.0),
        "split_mu": (M.make(duration=duration, v0=0.0, pedal=full, path=straight,
                            mu_road=(0.3, 1.0, 0.3, 1.0)), 1e9, 1.0),
        "mu_step": (M.make(duration=duration, v0=0.0, pedal=full), 1.5, 0.45),
        "corner": (M.make(duration=duration, v0=10.0, pedal=full, path=_corner_path(),
                          lookahead_time=0.3, lookahead_min=2.5), 1e9, 1.0),
        # part throttle: a feasible force demand, where slip-min has room to redistribute
        "corner_part": (M.make(duration=duration, v0=10.0, pedal=((0.0,), (0.4,), (1.0,)),
                               path=_corner_path(), lookahead_time=0.3, lookahead_min=2.5),
                        1e9, 1.0),
    }


def variants():
    out = {}
    for yaw in (True, False):
        sfx = "" if yaw else "_noyaw"
        for m in MODES:
            out[f"{m.value}{sfx}"] = variant(m, False, yaw)
        out[f"slipmin{sfx}"] = variant(TractionMode.NONE, True, yaw)
    return out


def kpis(tr, i: int) -> dict:
    """KPIs of run i of a batched `LoopTrace` (module docstring)."""
    g = lambda a: np.asarray(a[i], dtype=np.float64)
    vw = g(tr.omega) * 0.2228169
    vhub = g(tr.vx)[:, None] - g(tr.r)[:, None] * Y_WHEEL[None, :]
    lam = (vw - vhub) / np.maximum(np.maximum(vw, vhub), EPS)
    tq = g(tr.torque)
    drive = g(tr.pedal) > 0
    dl = lam[drive] - SLIP_TARGET if drive.any() else lam - SLIP_TARGET
    return {
        "distance_m": float(g(tr.distance)[-1]),
        "speed_m_s": float(g(tr.vx)[-1]),
        "slip_peak": float(np.max(lam)),
        "slip_rms_vs_target": float(np.sqrt(np.mean(dl ** 2))),
        "torque_chatter_Nm": float(np.mean(np.abs(np.diff(tq, axis=0)))),
        "yaw_rate_peak_rad_s": float(np.max(np.abs(g(tr.r)))),
        "heading_peak_deg": float(np.degrees(np.max(np.abs(g(tr.psi))))),
        "final_abs_y_m": float(abs(g(tr.y)[-1])),
        "energy_kJ": float(g(tr.e_batt)[-1] / 1e3),
        "util_peak": float(np.max(g(tr.util))),
        "util_rms": float(np.sqrt(np.mean(g(tr.util) ** 2))),
        "nonfinite": bool(not np.all(np.isfinite(tq))),
    }, lam


def kpis_main(tr, i: int) -> dict:
    """The same KPIs from run i of a batched `simulate` trace (module docstring), plus the
    peak body sideslip |β| [deg] (simulate flags SPUN_OUT beyond 0.5 rad = 28.6°)."""
    g = lambda a: np.asarray(a[i], dtype=np.float64)
    v = g(tr.vx)[:, None] - g(tr.r)[:, None] * Y_WHEEL[None, :]
    den = np.asarray(smooth_abs(v, 0.5), dtype=np.float64)
    dv = g(tr.slip) * den  # V_w − V
    vw = v + dv
    lam = dv / np.maximum(np.maximum(vw, v), EPS)
    tq = g(tr.torque)
    drive = g(tr.pedal) > 0
    dl = lam[drive] - SLIP_TARGET if drive.any() else lam - SLIP_TARGET
    return {
        "distance_m": float(g(tr.distance)[-1]),
        "speed_m_s": float(g(tr.vx)[-1]),
        "slip_peak": float(np.max(lam)),
        "slip_rms_vs_target": float(np.sqrt(np.mean(dl ** 2))),
        "torque_chatter_Nm": float(np.mean(np.abs(np.diff(tq, axis=0)))),
        "yaw_rate_peak_rad_s": float(np.max(np.abs(g(tr.r)))),
        "heading_peak_deg": float(np.degrees(np.max(np.abs(g(tr.psi))))),
        "final_abs_y_m": float(abs(g(tr.y)[-1])),
        "energy_kJ": float(g(tr.energy)[-1] / 1e3),
        "util_peak": float(np.max(g(tr.utilisation))),
        "util_rms": float(np.sqrt(np.mean(g(tr.utilisation) ** 2))),
        "nonfinite": bool(not np.all(np.isfinite(tq))),
        "beta_peak_deg": float(np.degrees(np.max(np.abs(np.arctan2(
            g(tr.vy), np.maximum(np.abs(g(tr.vx)), 0.5)))))),
    }


MAIN_VARIANTS = {
    "main_lp": ("lp", SlipMinConfig.closed_loop()),
    "main_slipmin": ("slipmin", SlipMinConfig.closed_loop()),
    "main_slipmin_noyaw": ("slipmin", SlipMinConfig.closed_loop(yaw_penalty=0.0)),
}
"""Main-loop variants: (ControllerParams.allocation_mode, SimConfig.slipmin)."""


def main_loop(scs: dict, duration: float, x_step: float, names=None) -> tuple[dict, float]:
    """The scenarios through `simulate` with the controller's allocator modes: {scenario:
    {variant: KPIs}} and the seconds taken (incl. compiles; one per variant)."""
    names = list(MAIN_VARIANTS) if names is None else names
    base = []
    for sn, (man, tstep, mu_after) in scs.items():
        sc = S.Scenario.default(man)
        if tstep < 1e8:
            surf = Surface.mu_step((1.0, 1.0), (float(np.mean(mu_after)), 1.0), x_step)
            sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, surface=surf))
        base.append((sn, sc))
    table: dict = {}
    t0 = time.perf_counter()
    for vn in names:
        mode, smc = MAIN_VARIANTS[vn]
        batch = S.stack_scenarios([dataclasses.replace(
            sc, controller=dataclasses.replace(sc.controller, allocation_mode=mode))
            for _, sc in base])
        res = S.simulate_batch(batch, S.SimConfig(duration=duration, slipmin=smc))
        jax.block_until_ready(res)
        for i, (sn, _) in enumerate(base):
            k = kpis_main(res.trace, i)
            k["status"] = int(res.status[i])
            k["spun_out"] = bool(int(res.status[i]) & int(S.Status.SPUN_OUT))
            k["path_error_m"] = float(res.kpis["path_error"][i])
            table.setdefault(sn, {})[vn] = k
    return table, time.perf_counter() - t0


def compare(out_dir: Path, duration: float, smoke: bool) -> dict:
    scs = scenarios(duration)
    vs = variants()
    if smoke:
        scs = {k: scs[k] for k in ("low_mu", "split_mu")}
        vs = {k: vs[k] for k in ("none", "src", "slipmin")}
    runs, keys = [], []
    for sn, (man, tstep, mu_after) in scs.items():
        for vn, var in vs.items():
            runs.append(LoopScenario.default(man, var, t_mu_step=tstep, mu_after=mu_after))
            keys.append((sn, vn))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *runs)
    t0 = time.perf_counter()
    tr = run_batch(batch, duration, SlipMinConfig.closed_loop())
    jax.block_until_ready(tr)
    secs = time.perf_counter() - t0
    table = {}
    lams = {}
    for i, (sn, vn) in enumerate(keys):
        k, lam = kpis(tr, i)
        table.setdefault(sn, {})[vn] = k
        lams[(sn, vn)] = lam
    # the μ step of the main loop: where the loop's `none` car is at 1.5 s
    x_step = 5.0
    if ("mu_step", "none") in keys:
        i = keys.index(("mu_step", "none"))
        x_step = float(np.interp(1.5, np.asarray(tr.t[i]), np.asarray(tr.x[i])))
    main, secs_main = main_loop(scs, duration, x_step,
                                names=["main_lp", "main_slipmin"] if smoke else None)
    for sn, rows in main.items():
        table[sn].update(rows)
    _figures(out_dir, tr, keys, lams, table, duration)
    return {"seconds_incl_compile": secs, "seconds_main_loop_incl_compile": secs_main,
            "runs": len(keys), "duration_s": duration, "mu_step_x_main_m": x_step,
            "table": table}


def _figures(out_dir, tr, keys, lams, table, duration):
    from matplotlib.figure import Figure

    names = sorted({s for s, _ in keys}, key=[s for s, _ in keys].index)
    vnames = sorted({v for _, v in keys}, key=[v for _, v in keys].index)
    all_v = list(table[names[0]])
    for what in ("slip", "torque"):
        yaws = [y for y in (True, False) if any(v.endswith("_noyaw") != y for v in vnames)]
        fig = Figure(figsize=(6.5 * len(yaws), 3.2 * len(names)))
        for r, sn in enumerate(names):
            for c, yaw in enumerate(yaws):
                ax = fig.add_subplot(len(names), len(yaws), len(yaws) * r + c + 1)
                for i, (s, v) in enumerate(keys):
                    if s != sn or (v.endswith("_noyaw") == yaw):
                        continue
                    t = np.asarray(tr.t[i])
                    if what == "slip":
                        yv = lams[(s, v)].mean(axis=1)
                    else:
                        yv = np.asarray(tr.torque[i]).mean(axis=1)
                    ax.plot(t, yv, label=v, lw=1)
                if what == "slip":
                    ax.axhline(SLIP_TARGET, color="k", ls=":", lw=0.8)
                    ax.set_ylim(-0.2, 1.05)
                ax.set_title(f"{sn}, {'with' if yaw else 'without'} PER yaw control")
                ax.set_xlabel("t [s]")
                ax.set_ylabel("mean slip ratio λ (eq 2.1)" if what == "slip"
                              else "mean motor torque [N·m]")
                ax.legend(fontsize=6, ncol=3)
        fig.tight_layout()
        save_figure(fig, out_dir / f"{what}_traces.png")
    kp = ("distance_m", "slip_rms_vs_target", "torque_chatter_Nm", "yaw_rate_peak_rad_s",
          "energy_kJ")
    fig = Figure(figsize=(14, 2.6 * len(kp)))
    for r, k in enumerate(kp):
        ax = fig.add_subplot(len(kp), 1, r + 1)
        w = 0.8 / len(all_v)
        for j, v in enumerate(all_v):
            ax.bar(np.arange(len(names)) + j * w, [table[s][v][k] for s in names], w,
                   label=v)
        ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, names)
        ax.set_ylabel(k)
        if r == 0:
            ax.legend(fontsize=6, ncol=6)
    fig.tight_layout()
    save_figure(fig, out_dir / "kpis.png")


def parity(n: int, seed: int = 0) -> dict:
    """Slip-min solver vs exact (module docstring)."""
    from tvsjax import allocator as al
    from tvsjax.allocation import slipmin as sm
    from tvsjax.allocation.cases import random_inputs

    inp, _ = random_inputs(n, seed)
    rng = np.random.default_rng(seed + 1)
    base = jax.vmap(lambda kw: al.build_problem(**kw))(
        {k: jnp.asarray(v, jnp.float32) for k, v in inp.items()})
    force = rng.uniform(-1500.0, 3500.0, n)
    mu = rng.uniform(0.3, 1.6, (n, 4))
    fz = rng.uniform(0.0, 1400.0, (n, 4))
    fy = rng.normal(0.0, 600.0, (n, 4))
    out = {"n": n}
    for comb in (False, True):
        cfg = sm.SlipMinConfig(combined=comb)
        probs = jax.vmap(lambda b, f, m, z, y: sm.build_slipmin_problem(
            b, force=f, mu=m, fz=z, fy=y))(base, jnp.asarray(force, jnp.float32),
                                             jnp.asarray(mu, jnp.float32),
                                             jnp.asarray(fz, jnp.float32),
                                             jnp.asarray(fy, jnp.float32))
        t0 = time.perf_counter()
        res = jax.jit(jax.vmap(sm.solve_slipmin, in_axes=(0, None)))(probs, cfg)
        jax.block_until_ready(res)
        t_jax = time.perf_counter() - t0
        with jax.enable_x64(True):
            p64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64)
                               if np.asarray(x).dtype.kind == "f" else x, probs)
            ex = sm.solve_slipmin_exact(p64, cfg)
            lp = sm.solve_slipmin_exact(p64, sm.SlipMinConfig(weight=0.0, combined=comb))
        st = np.asarray(res.status)
        dT = np.abs(np.asarray(res.torque) - ex["torque"]).max(axis=1)
        found = ex["found"] & lp["found"]
        out["combined" if comb else "x_only"] = {
            "exact_found": int(found.sum()),
            "worst_torque_gap_Nm": float(dT[found].max()),
            "worst_torque_gap_not_failed_Nm": float(dT[found & ((st & 8) == 0)].max()),
            "problems_over_1e-3_Nm": int((dT[found] > 1e-3).sum()),
            "median_torque_gap_Nm": float(np.median(dT[found])),
            "worst_z_gap_vs_exact_qp": float(np.abs(np.asarray(res.util_max)
                                                    - ex["util_max"])[found].max()),
            "worst_z_excess_vs_exact_lp": float((np.asarray(res.util_max)
                                                 - lp["util_max"])[found].max()),
            "failed_flags": int(((st & 8) != 0).sum()),
            "invalid_flags": int(((st & 16) != 0).sum()),
            "status_counts": {str(k): int(v) for k, v in zip(*np.unique(st,
                                                                        return_counts=True),
                                                             strict=True)},
            "jax_seconds_incl_compile": t_jax,
        }
    return out


def tune(steps: int, smoke: bool = False) -> dict:
    """The tuning hook `tvsjax.traction.tune.tune_src` (module docstring): Adam on ln k_p,
    ln k_i of SRC on a 3 m/s low-μ (0.5) launch, validated on μ = 0.4 with the exact LP."""
    from tvsjax.traction.tune import SRCLaunch, tune_src

    launch = SRCLaunch(v0=3.0, duration=0.3 if smoke else 0.6, mu=(0.5,))
    r = tune_src(launch, heldout_mu=(0.4,), steps=steps)
    return {"objective": "-mean distance [m] after the launch, full pedal, SRC with PER yaw",
            "launch": dataclasses.asdict(launch), "heldout_mu": [0.4],
            "gains0": r.gains0, "gains": r.gains, "history": r.history,
            "train_before": r.train_before, "train_after": r.train_after,
            "heldout_exact_before": r.heldout_before, "heldout_exact_after": r.heldout_after,
            "improved": r.improved}


def grad_check(duration: float = 0.45) -> dict:
    """AD against central differences of the SRC launch objective in float64, from rest and
    from 3 m/s: the gradient, FD at h = 1e-1 … 1e-8 (per unit ln gain) and the spread of
    J over ±1e-4 in ln k_p (21 points), which shows whether J is smooth at the FD scale."""
    from tvsjax.traction.tune import SRCLaunch, launch_batch, objective, src_theta

    out = {}
    with jax.enable_x64(True):
        f = jax.jit(lambda th, b: objective(th, b, duration))
        vg = jax.jit(jax.value_and_grad(lambda th, b: objective(th, b, duration)))
        grid = jax.jit(jax.vmap(lambda d, th, b: objective(th.at[0].add(d), b, duration),
                                in_axes=(0, None, None)))
        for v0 in (0.0, 3.0):
            b = launch_batch(SRCLaunch(v0=v0, duration=duration, mu=(0.5,)))
            th = src_theta(b)
            j, g = vg(th, b)
            fd = {}
            for h in (1e-1, 1e-2, 1e-3, 1e-4, 1e-6, 1e-8):
                fd[f"{h:g}"] = [float((f(th + h * e, b) - f(th - h * e, b)) / (2 * h))
                                for e in jnp.eye(2)]
            js = np.asarray(grid(jnp.linspace(-1e-4, 1e-4, 21), th, b)) - float(j)
            out[f"v0={v0:g}"] = {"J": float(j), "ad": [float(x) for x in g], "fd": fd,
                                 "grid_spread_m": float(js.max() - js.min())}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/seed002_compare")
    ap.add_argument("--smoke", action="store_true", help="2 scenarios x 3 variants, 0.45 s")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--parity", type=int, default=0, help="run the parity check on N problems")
    ap.add_argument("--tune", type=int, default=-1, help="run the SRC tuning hook (steps)")
    ap.add_argument("--grad-check", action="store_true",
                    help="AD vs finite differences of the SRC launch objective (float64)")
    a = ap.parse_args(argv)
    out_dir = Path(a.out)
    if a.parity > 0:
        res = parity(a.parity)
        write_json(out_dir / "parity.json", res)
        for k in ("x_only", "combined"):
            r = res[k]
            print(f"{k}: worst torque gap {r['worst_torque_gap_Nm']:.3g} N·m (not FAILED: "
                  f"{r['worst_torque_gap_not_failed_Nm']:.3g}; > 1e-3: "
                  f"{r['problems_over_1e-3_Nm']}), z vs QP "
                  f"{r['worst_z_gap_vs_exact_qp']:.3g}, z excess vs LP "
                  f"{r['worst_z_excess_vs_exact_lp']:.3g}, failed {r['failed_flags']}")
        print(f"wrote {out_dir}")
        return 0
    if a.grad_check:
        res = grad_check()
        write_json(out_dir / "grad_check.json", res)
        for k, r in res.items():
            print(f"{k}: J {r['J']:.6f} AD {r['ad']} spread over ±1e-4: "
                  f"{r['grid_spread_m']:.3g} m")
            for h, v in r["fd"].items():
                print(f"   FD h={h}: {v}")
        print(f"wrote {out_dir}")
        return 0
    if a.tune >= 0:
        res = tune(a.tune, a.smoke)
        write_json(out_dir / "tune.json", res)
        print(f"{res['gains0']} -> {res['gains']}; train J {res['train_before']:.4f} -> "
              f"{res['train_after']:.4f}; held-out (exact LP) J "
              f"{res['heldout_exact_before']:.4f} -> {res['heldout_exact_after']:.4f} "
              f"(improved: {res['improved']})")
        print(f"wrote {out_dir}")
        return 0
    duration = 0.45 if a.smoke else a.duration
    res = compare(out_dir, duration, a.smoke)
    res["smoke"] = a.smoke
    write_json(out_dir / "compare.json", res)
    cols = ("distance_m", "speed_m_s", "slip_peak", "slip_rms_vs_target", "torque_chatter_Nm",
            "yaw_rate_peak_rad_s", "heading_peak_deg", "energy_kJ", "util_peak")
    print("scenario    variant            " + " ".join(f"{c[:12]:>12}" for c in cols))
    for sn, rows in res["table"].items():
        for vn, k in rows.items():
            print(f"{sn:11} {vn:18} " + " ".join(f"{k[c]:12.3f}" for c in cols))
    print(f"wrote {out_dir} ({res['seconds_incl_compile']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
