"""Seed 003's test programme on simulated runs: C₀ estimation and road classification.

For each car (the seed's compact SUV, Table I as a plant preset: `friction.seed003_vehicle`,
and the PER22 car) and each road surface (dry asphalt, wet, packed snow, ice:
`tvsjax.surface.PRESETS`) three open-loop steering programmes are driven at constant speed
(held by an equal-torque speed controller, no torque vectoring), each in two phases, as in the
seed (Fig. 11: "driver steering input was exerted at approximately t = 17 sec, and the
estimated C0 had already converged"):

1. 0–2 s straight; 2 s to `t_earnest` a MILD sine (small road-wheel angle, 0.5 Hz): the
   excitation from which the estimate must converge;
2. from `t_earnest` the manoeuvre "in earnest": `sine` (the mild sine goes on, Figs 9, 11,
   14), `slalom` (a large 0.5 Hz sine, Figs 12, 15) or `dlc` (an open-loop double-lane-change
   steering pattern, Fig. 13).

The estimator (`tvsjax.estimation.friction`, parameters `FrictionEstimatorParams.from_plant`)
runs in the loop on the car's signals (a_y, r, v_x, mean front road-wheel angle). The true
normalised cornering stiffness per axle is the plant tire's origin slope R'(0)·C(F_z)/F_z at
the static(+aero) axle load times the surface's stiffness scale; the reference C₀ is the mean
of front and rear (the seed assumes C₀ = C_f0 ≈ C_r0).

Printed and written to `--out/summary.json`, per car, surface and programme: convergence time
(first time after which the estimate stays within ±15 % of the reference to the end of the
run, measured from the start of the mild sine), steady error (mean relative error over the
last 25 % of the run), classification accuracy (share of samples, from the first valid one,
classified as the true surface; and before `t_earnest`), the final class. Figures
(`c0_<car>.png`: C₀ estimate against time with the true values; `scatter_<car>.png`:
normalised force difference y against slip difference φ, updating samples) like the seed's.

    python3 experiments/seed003_reproduce.py --out runs/seed003
    python3 experiments/seed003_reproduce.py --out /tmp/s3 --smoke   # 2 runs, 4 s each
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MPLBACKEND", "Agg")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tvsjax import dynamics as dyn  # noqa: E402
from tvsjax import surface as srf  # noqa: E402
from tvsjax.estimation import friction as fr  # noqa: E402

DT = 0.015
"""Sample / controller period [s] (TVS_SPEC 1)."""
BAND = 0.15
"""Relative band of the convergence time."""

CARS = {
    # speed [m/s]; road-wheel amplitudes [deg] of the mild sine, slalom and DLC
    "seed003": dict(speed=16.7, mild=1.0, slalom=4.0, dlc=3.0),
    "per22": dict(speed=15.0, mild=1.0, slalom=4.0, dlc=3.0),
}
PROGRAMMES = ("sine", "slalom", "dlc")


def plant_for(car: str, surface: srf.Surface) -> dyn.PlantParams:
    if car == "seed003":
        return fr.seed003_vehicle(surface=surface)
    return dyn.PlantParams.per22(surface=surface)


def steer_profile(prog: str, amp: dict, t: np.ndarray, t_earnest: float, ratio: float):
    """Steering-wheel angle [rad] at times t for a programme (road-wheel amplitudes × ratio)."""
    d = np.deg2rad
    mild = d(amp["mild"]) * np.sin(2 * np.pi * 0.5 * (t - 2.0)) * (t >= 2.0)
    if prog == "sine":
        road = mild
    elif prog == "slalom":
        big = d(amp["slalom"]) * np.sin(2 * np.pi * 0.5 * (t - t_earnest))
        road = np.where(t < t_earnest, mild, big)
    else:  # open-loop DLC pattern: +, −−, + half sines at 0.6 Hz, then straight
        tau = t - t_earnest
        f = 0.6
        pat = np.sin(2 * np.pi * f * tau) * (tau < 1 / f) - np.sin(2 * np.pi * f * tau) * (
            (tau >= 1.5 / f) & (tau < 2.5 / f)
        )
        road = np.where(t < t_earnest, mild, d(amp["dlc"]) * pat)
    return road * ratio


def _steer_ratio(plant: dyn.PlantParams) -> float:
    """Steering-wheel angle per mean front road-wheel angle at small angles."""
    from tvsjax.steering import tire_angles

    tl, tr = tire_angles(plant.steering, jnp.deg2rad(10.0))
    tl0, tr0 = tire_angles(plant.steering, 0.0)
    return float(jnp.deg2rad(10.0) / (0.5 * (tl + tr - tl0 - tr0)))


def run_one(plant: dyn.PlantParams, est: fr.FrictionEstimatorParams, steer: jax.Array,
            v_target: jax.Array):  # fmt: skip
    """Drive ONE car through `steer` (T,) [rad] at `v_target` with the estimator in the loop."""
    st0 = dyn.PlantState.initial(v_target, params=plant)
    e0 = fr.init(est)
    n_mot = 4.0

    def body(carry, sw):
        ps, es = carry
        # equal-torque speed hold: F = m·(v_t − v)·1/s + drag
        drag = 0.5 * plant.rho_air * plant.cda * ps.vx * jnp.abs(ps.vx)
        f_req = plant.mass * 1.0 * (v_target - ps.vx) + drag
        tq = jnp.clip(f_req * plant.r_eff / (n_mot * plant.gear * plant.eta_gb), -plant.t_max,
                      plant.t_max)  # fmt: skip
        ps, out = dyn.step(plant, ps, dyn.PlantInput(steer=sw, torque=tq), DT)
        delta = 0.5 * (out.steer[0] + out.steer[1])
        es, eo = fr.step(est, es, ps.ay, ps.r, ps.vx, delta, DT)
        rec = dict(vx=ps.vx, vy=ps.vy, r=ps.r, ay=ps.ay, delta=delta, fz=out.fz, x=ps.x)
        return (ps, es), (rec, eo)

    _, (rec, eo) = jax.lax.scan(body, (st0, e0), steer)
    return rec, eo


def true_c0(plant: dyn.PlantParams, surface_stiffness: float, vx) -> tuple[np.ndarray, ...]:
    """True per-axle normalised cornering stiffness at the static + aero axle loads."""
    geo = plant.geometry
    L = float(geo.lf + geo.lr)
    w = float(plant.mass * plant.g) + 0.5 * float(plant.rho_air * plant.cla) * np.square(vx)
    fzf, fzr = w * float(geo.lr) / L / 2, w * float(geo.lf) / L / 2
    c = lambda fz: np.asarray(srf.normalised_cornering_stiffness(plant.tire, jnp.asarray(fz)))  # noqa: E731
    return c(fzf) * surface_stiffness, c(fzr) * surface_stiffness


def _convergence(t, inside, t_start, t_end):
    """First time (from t_start) after which `inside` holds until t_end; None if never."""
    win = (t >= t_start) & (t <= t_end)
    tw, iw = t[win], inside[win]
    bad = np.nonzero(~iw)[0]
    k = 0 if bad.size == 0 else bad[-1] + 1
    return float(tw[k] - t_start) if k < tw.size else None


def metrics(t, c0_est, c0_ref, cls, status, true_cls, t_start, t_earnest):
    err = (c0_est - c0_ref) / c0_ref
    inside = np.abs(err) <= BAND
    before = (t >= t_earnest - 3.0) & (t < t_earnest)
    tail = t >= t[0] + 0.75 * (t[-1] - t[0])
    valid = (status & int(fr.Status.NOT_EXCITED)) == 0
    acc_all = float(np.mean(cls[valid] == true_cls)) if valid.any() else 0.0
    early = valid & (t < t_earnest)
    acc_early = float(np.mean(cls[early] == true_cls)) if early.any() else None
    return dict(
        convergence_time_s=_convergence(t, inside, t_start, t_earnest),
        convergence_time_to_end_s=_convergence(t, inside, t_start, t[-1]),
        rel_error_before_earnest=float(np.mean(err[before])) if before.any() else None,
        steady_rel_error=float(np.mean(err[tail])),
        c0_final=float(c0_est[-1]),
        c0_ref=float(np.mean(c0_ref[tail])),
        accuracy=acc_all,
        accuracy_before_earnest=acc_early,
        first_valid_s=float(t[np.argmax(valid)]) if valid.any() else None,
        final_class_index=int(cls[-1]),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--smoke", action="store_true", help="tiny size for the test suite")
    args = ap.parse_args(argv)
    from tvsjax._io import save_figure, write_json

    if args.smoke:
        cars, surfaces, progs, duration, t_earnest = (
            ("seed003",),
            ("dry", "packed_snow"),
            ("sine",),
            4.0,
            3.0,
        )  # noqa: E501
    else:
        cars, surfaces, progs, duration, t_earnest = (
            tuple(CARS),
            tuple(srf.PRESETS),
            PROGRAMMES,
            30.0,
            17.0,
        )  # noqa: E501
    t = DT * np.arange(1, int(round(duration / DT)) + 1)
    results, figdata = [], {}
    t0 = time.perf_counter()
    for car in cars:
        base = plant_for(car, srf.Surface.preset("dry"))
        est = fr.FrictionEstimatorParams.from_plant(base)
        # a neutral prior (geometric mean of the class table), so that the convergence time
        # is not flattered on the class the default prior (dry) already names
        est = eqx.tree_at(lambda e: e.theta0, est, jnp.exp(jnp.mean(jnp.log(est.class_c0))))
        ratio = _steer_ratio(base)
        names, plants, steers = [], [], []
        for s in surfaces:
            for prog in progs:
                names.append((s, prog))
                plants.append(plant_for(car, srf.Surface.preset(s)))
                steers.append(steer_profile(prog, CARS[car], t, t_earnest, ratio))
        batch = jax.tree.map(lambda *xs: jnp.stack(xs), *plants)
        steer = jnp.asarray(np.stack(steers))
        v = jnp.full(len(names), CARS[car]["speed"])
        run = eqx.filter_jit(jax.vmap(run_one, in_axes=(0, None, 0, 0)))
        rec, eo = jax.device_get(run(batch, est, steer, v))
        for i, (s, prog) in enumerate(names):
            stiff = srf.PRESETS[s][1]
            cf, cr = true_c0(base, stiff, rec["vx"][i])
            ref = 0.5 * (cf + cr)
            # wet asphalt is not a class of its own (friction.CLASSES): its right answer is dry
            true_cls = est.class_names.index(s if s in est.class_names else "dry")
            m = metrics(t, eo.c0[i], ref, eo.class_index[i], eo.status[i], true_cls, 2.0, t_earnest)
            k_cls = m.pop("final_class_index")
            m["final_class"] = est.class_names[k_cls] if k_cls >= 0 else "not enough excitation"
            m.update(car=car, surface=s, programme=prog, c0_front_true=float(np.mean(cf)),
                     c0_rear_true=float(np.mean(cr)),
                     ay_peak=float(np.max(np.abs(rec["ay"][i]))),
                     updating_share=float(np.mean(eo.gate[i] > 0.5)))  # fmt: skip
            results.append(m)
            figdata.setdefault(car, []).append((s, prog, eo.c0[i], cf, cr, eo.phi[i], eo.y[i],
                                                eo.gate[i]))  # fmt: skip
    wall = time.perf_counter() - t0

    os.makedirs(args.out, exist_ok=True)
    for car, rows in figdata.items():
        save_figure(_c0_figure(car, t, rows, t_earnest), os.path.join(args.out, f"c0_{car}.png"))
        save_figure(_scatter_figure(car, rows), os.path.join(args.out, f"scatter_{car}.png"))
    write_json(os.path.join(args.out, "summary.json"), dict(
        smoke=args.smoke, duration_s=duration, t_earnest_s=t_earnest, band=BAND,
        cars={c: CARS[c] for c in cars}, results=results, wall_s=wall,
        seed_reference={"dry": 12.0, "packed_snow": 2.5}))  # fmt: skip

    print(f"t_conv: time from the start of the mild sine (2 s) after which the estimate stays "
          f"within +-{100 * BAND:.0f} % of C0 ref until t = {t_earnest} s (the steering 'in "
          f"earnest'); valid@: time the estimate became valid (enough excitation); err<E: mean "
          f"error over the 3 s before t_earnest; err_end: over the last 25 %; acc: share of "
          f"valid samples in the right class (wet asphalt's right class is dry)")  # fmt: skip
    hdr = (f"{'car':8s} {'surface':12s} {'prog':7s} {'C0 ref':>7s} {'Cf0':>6s} {'Cr0':>6s} "
           f"{'C0 end':>7s} {'valid@':>6s} {'t_conv':>6s} {'err<E%':>6s} {'err_end%':>8s} "
           f"{'acc':>5s} "
           f"{'ay_pk':>5s} final")  # fmt: skip
    print(hdr)
    fmt = lambda v, f, w: " " * (w - 1) + "-" if v is None else format(v, f)  # noqa: E731
    for m in results:
        eb = None if m["rel_error_before_earnest"] is None else 100 * m["rel_error_before_earnest"]
        print(f"{m['car']:8s} {m['surface']:12s} {m['programme']:7s} {m['c0_ref']:7.2f} "
              f"{m['c0_front_true']:6.2f} {m['c0_rear_true']:6.2f} {m['c0_final']:7.2f} "
              f"{fmt(m['first_valid_s'], '6.2f', 6)} "
              f"{fmt(m['convergence_time_s'], '6.2f', 6)} {fmt(eb, '6.1f', 6)} "
              f"{100 * m['steady_rel_error']:8.1f} {m['accuracy']:5.2f} "
              f"{m['ay_peak']:5.2f} {m['final_class']}")  # fmt: skip
    # the seed's figures: C0 ≈ 12 on dry asphalt and ≈ 2.5 on packed snow (its Figs 9, 11-15)
    sine = {m["surface"]: m for m in results if m["car"] == "seed003" and m["programme"] == "sine"}
    if "dry" in sine and "packed_snow" in sine:
        d, s_ = sine["dry"], sine["packed_snow"]
        print(f"seed 003 reports C0 ~ 12 (dry) and ~ 2.5 (packed snow), ratio {2.5 / 12:.3f}; "
              f"its Table I stiffnesses at its static axle loads give C_f0 = "
              f"{d['c0_front_true']:.2f}, C_r0 = {d['c0_rear_true']:.2f} on dry; estimated here "
              f"(seed car, sine): dry {d['c0_final']:.2f}, packed snow {s_['c0_final']:.2f}, "
              f"ratio {s_['c0_final'] / d['c0_final']:.3f} (the snow/dry stiffness ratio of the "
              f"surface model is the seed's 0.21 by construction)")  # fmt: skip
    print(f"wrote {args.out} ({len(results)} runs, {wall:.1f} s incl. compile)")
    return 0


def _c0_figure(car, t, rows, t_earnest):
    from matplotlib.figure import Figure

    progs = sorted({r[1] for r in rows}, key=PROGRAMMES.index)
    fig = Figure(figsize=(5 * len(progs), 4), constrained_layout=True)
    axes = fig.subplots(1, len(progs), squeeze=False)[0]
    for ax, prog in zip(axes, progs, strict=False):
        for k, (s, _p, c0, cf, cr, *_rest) in enumerate(r for r in rows if r[1] == prog):
            col = f"C{k}"
            ax.plot(t, c0, color=col, label=f"{s} estimate")
            ax.plot(t, 0.5 * (cf + cr), color=col, ls="--", lw=1, label=f"{s} true (mean)")
            ax.fill_between(t, np.minimum(cf, cr), np.maximum(cf, cr), color=col, alpha=0.15)
        ax.axvline(t_earnest, color="k", lw=0.8, ls=":")
        ax.set(title=f"{car}: {prog}", xlabel="t [s]", ylabel="C0 [1/rad]", yscale="log")
        ax.legend(fontsize=7)
    return fig


def _scatter_figure(car, rows):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 5), constrained_layout=True)
    ax = fig.subplots()
    for k, s in enumerate(dict.fromkeys(r[0] for r in rows)):
        phis = np.concatenate([r[5][r[7] > 0.5] for r in rows if r[0] == s])
        ys = np.concatenate([r[6][r[7] > 0.5] for r in rows if r[0] == s])
        ax.scatter(np.rad2deg(np.abs(phis)), np.abs(ys), s=3, color=f"C{k}", label=s)
    ax.set(title=f"{car}: force vs slip difference (updating samples)",
           xlabel="|α_f − α_r| [deg]", ylabel="|μ_f − μ_r| [-]")  # fmt: skip
    ax.legend()
    return fig


if __name__ == "__main__":
    sys.exit(main())
