"""Driver vs steering robot (seed 001 5.7): which criteria separate two tire variants?

    PYTHONPATH=$PWD python3 experiments/seed001_repeatability.py [--smoke] [--n N]
        [--scale 0.85] [--out DIR]

Two PER22 variants differ only in the tire's cornering stiffness (the C(F_z) spline scaled by
1.0 and by `--scale`; the seed varied the inflation pressure, which mainly moves C). Each
procedure is driven N times per variant by the robot and by the stochastic human
(`tvsjax.criteria.human`: stated error distributions), with sensor noise on the logged
channels; per criterion the spread (std) per driver and variant, Welch's t-test between the
variants, and the verdict: separates with both drivers, the robot only, the human only, or
neither.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def procedures(smoke: bool):
    d = 0.75 if smoke else 1.0
    return [
        (
            "ramp_steer",
            "ramp_steer",
            dict(speed=15.0, rate_deg_s=20.0, t_start=1.0, duration=7.0 * d),
        ),
        (
            "step_steer",
            "step_steer",
            dict(speed=15.0, steer_deg=30.0, t_step=1.0, duration=4.0 * d),
        ),
        ("sine_step", "sine_step", dict(speed=15.0, steer_deg=30.0, t_start=1.0, duration=4.0 * d)),
        (
            "impulse_steer",
            "impulse_steer",
            dict(speed=15.0, steer_deg=90.0, t_start=1.0, duration=3.0),
        ),
        ("full_brake", "braking", dict(speed=19.4, t_brake=1.0, duration=3.0)),
    ]


def variants(scale: float):
    import equinox as eqx

    from tvsjax.dynamics import PlantParams

    base = PlantParams.per22()
    soft = eqx.tree_at(lambda p: p.tire.c_val, base, base.tire.c_val * scale)
    return {"C x1.00": base, f"C x{scale:.2f}": soft}


def main(argv=None) -> int:
    from tvsjax.criteria import human, repeatability

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=None, help="repeats per driver and variant")
    ap.add_argument("--scale", type=float, default=0.85, help="stiffness scale of variant B")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    n = args.n if args.n is not None else (3 if args.smoke else 8)
    drivers = {"robot": human.DriverErrors.robot(), "human": human.DriverErrors.human()}
    out = repeatability.study(
        procedures(args.smoke), variants(args.scale), drivers, n, seed=args.seed
    )
    tm = out["timing"]
    va, vb = out["variants"]
    print(
        f"{tm['n_runs']} runs ({n} per procedure, variant and driver) of {tm['duration_s']:.1f}"
        f" s simulated in {tm['simulate_s']:.1f} s on {tm['backend']} (incl. compilation)"
    )
    print(f"variants A = {va}, B = {vb}; Welch t-test, separates if p < {out['alpha']}")
    print(
        f"{'procedure':14s} {'criterion':42s} {'driver':6s} {'mean A':>11s} {'mean B':>11s}"
        f" {'std A':>10s} {'std B':>10s} {'p':>9s}  verdict"
    )
    for pname, p in out["procedures"].items():
        for cname, c in p["criteria"].items():
            for dname, d in c["drivers"].items():
                print(
                    f"{pname:14s} {cname:42s} {dname:6s} {d['mean'][0]:11.4g} "
                    f"{d['mean'][1]:11.4g} {d['std'][0]:10.3g} {d['std'][1]:10.3g} "
                    f"{d['p_value']:9.2g}  {c['verdict'] if dname == 'human' else ''}"
                )
        if p["status_nonzero"]:
            print(f"{'':14s} ({p['status_nonzero']} runs with a non-OK simulation status)")
    if args.out is not None:
        from tvsjax._io import write_json

        write_json(args.out / "seed001_repeatability.json", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
