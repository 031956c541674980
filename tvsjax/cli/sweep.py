"""`tvsjax sweep` and `tvsjax sensitivity`: parameter sweeps and autodiff sensitivities.

    tvsjax sweep SPEC.toml [--out DIR] [--backend local|ray] [--ray-address ADDR]
                 [--workers N] [--cpus-per-worker C] [--gpus-per-worker G] [--resume]
    tvsjax sweep --example [--out FILE]           an example spec to edit
    tvsjax sensitivity SPEC.toml --out DIR [--at base|center]

The spec format and the run directory are described in `tvsjax.sweep`. The spec is validated
(parameter names, ranges, units, design size, the base job, the output directory and, for
`--backend ray`, the cluster address) before anything is compiled or simulated.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tvsjax._errors import UserError
from tvsjax._progress import compiling
from tvsjax.cli.args import add_progress_arg, add_run_dir_args, mode_of, positive_int


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="parameter sweep (grid, random, Latin hypercube, Sobol) into a results table",
        description="Run a sweep spec (TOML: [sweep], [[parameter]] and the base job's "
        "[simulation] and one [[scenario]]; see 'tvsjax sweep --example') in chunks, each one "
        "compiled batched call; every finished chunk is saved, so a killed sweep continues "
        "with --resume. Writes results.parquet (or .csv without pyarrow), summary.json and "
        "figures into --out.",
    )
    p.add_argument("spec", nargs="?", type=Path, help="sweep spec (TOML)")
    p.add_argument("--example", action="store_true", help="print (or --out) an example spec")
    add_run_dir_args(p, out_help="run directory (default: runs/sweep_<spec name>; with "
                     "--example: a file for the example spec)", required=False, resume=True,
                     force=True)  # fmt: skip
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: this process, sharded over its JAX devices; ray: Ray actors "
        "(pip install 'tvsjax[ray]')",
    )
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="Ray cluster to join (HOST:PORT of the head, ray://HOST:10001, or "
        "auto); default: start a local Ray with workers x cpus-per-worker CPUs",
    )
    p.add_argument("--workers", type=positive_int, default=None,
                   help="Ray actors (default 2; --backend ray only)")  # fmt: skip
    p.add_argument("--cpus-per-worker", type=float, default=None,
                   help="Ray num_cpus per actor (default 1)")  # fmt: skip
    p.add_argument("--gpus-per-worker", type=float, default=None,
                   help="Ray num_gpus per actor (default 0)")  # fmt: skip
    p.add_argument(
        "--cache-dir",
        help="persistent JAX compilation cache of the Ray actors "
        "(default $TVSJAX_JAX_CACHE or ~/.cache/tvsjax/jax on each node)",
    )
    p.add_argument("--check", action="store_true", help="validate the spec and exit")
    p.add_argument("--no-figures", action="store_true", help="do not write the figures")
    add_progress_arg(p)
    p.set_defaults(func=_sweep)

    s = subparsers.add_parser(
        "sensitivity",
        help="autodiff Jacobian and elasticities of the KPIs w.r.t. a spec's parameters",
        description="At one point (the base job's values, or the centre of the ranges), "
        "compute dKPI/dparam for every KPI and parameter of a sweep spec in one compiled "
        "forward- or reverse-mode call, the elasticities (dKPI/KPI)/(dp/p), a ranked table "
        "(sensitivities.json, .csv) and tornado charts. Use --x64 for accurate derivatives.",
    )
    s.add_argument("spec", type=Path, help="sweep spec (TOML); only [sweep].kpis is used")
    s.add_argument("--out", required=True, type=Path, help="directory to write into")
    s.add_argument(
        "--at",
        choices=("base", "center"),
        default="base",
        help="the point: base job values (default) or the ranges' centres",
    )
    s.add_argument(
        "--mode",
        choices=("auto", "jacfwd", "jacrev"),
        default="auto",
        help="auto: jacfwd when #params <= #KPIs, else jacrev",
    )
    s.set_defaults(func=_sensitivity)


def _sweep(args) -> int:
    from tvsjax import sweep as sw
    from tvsjax._io import write_text

    if args.example:
        if args.spec is not None or args.check:
            raise UserError("--example prints the example spec and takes no SPEC or --check; "
                            "write it with --example --out FILE, then check that file")  # fmt: skip
        if args.out is None:
            sys.stdout.write(sw.EXAMPLE_SPEC)
        else:
            write_text(args.out, sw.EXAMPLE_SPEC)
            print(f"wrote {args.out}")
        return 0
    if args.spec is None:
        raise UserError("give a sweep spec (TOML), or --example to print one")
    mode = mode_of(args)
    if args.backend == "ray":
        cpus = 1.0 if args.cpus_per_worker is None else args.cpus_per_worker
        gpus = 0.0 if args.gpus_per_worker is None else args.gpus_per_worker
        if not cpus > 0 or not gpus >= 0:
            raise UserError(f"--cpus-per-worker must be > 0 and --gpus-per-worker >= 0, got "
                            f"{cpus:g} and {gpus:g}")  # fmt: skip
        backend = sw.RayBackend(
            address=args.ray_address,
            workers=2 if args.workers is None else args.workers,
            num_cpus=cpus,
            num_gpus=gpus,
            cache_dir=args.cache_dir,
        )
    else:
        for flag, v in (("--ray-address", args.ray_address), ("--workers", args.workers),
                        ("--cpus-per-worker", args.cpus_per_worker),
                        ("--gpus-per-worker", args.gpus_per_worker),
                        ("--cache-dir", args.cache_dir)):  # fmt: skip
            if v is not None:
                raise UserError(f"{flag} needs --backend ray (the local backend runs in this "
                                "process, on its JAX devices)")  # fmt: skip
        backend = sw.LocalBackend()
    spec = sw.load_spec(args.spec)
    print(
        f"{args.spec}: {spec.design} design, {spec.n} points x {len(spec.parameters)} "
        f"parameters, {spec.n_chunks} chunk(s) of {spec.chunk}, "
        f"{spec.job.simulation.duration:g} s of {spec.job.runs[0].name}",
        file=sys.stderr,
    )
    if args.check:
        for p in spec.parameters:
            print(f"  {p.name}: [{p.lo:g}, {p.hi:g}] {p.unit} {p.scale}")
        return 0
    out = args.out if args.out is not None else Path("runs") / f"sweep_{args.spec.stem}"
    res = sw.run_sweep(
        spec,
        out,
        backend=backend,
        resume=mode == "resume",
        force=mode == "force",
        progress=not args.no_progress,
        figures=not args.no_figures,
    )
    t = res.summary["timing"]
    rate = t["points_per_s"]
    print(
        f"wrote {res.table_path} ({spec.n} rows; status {res.summary['status_counts']}); "
        f"compile {t['compile_s'] or 0:.1f} s, "
        + (f"{rate:.1f} points/s" if rate else "nothing left to simulate")
    )
    return 0


def _sensitivity(args) -> int:
    from tvsjax import sweep as sw

    spec = sw.load_spec(args.spec)
    mode = args.mode if args.mode != "auto" else sw.jacobian_mode(len(spec.parameters),
                                                                  len(spec.kpis))  # fmt: skip
    compiling(f"the KPI Jacobian ({mode}, {len(spec.parameters)} parameters x "
              f"{len(spec.kpis)} KPIs) of {spec.job.runs[0].name}")  # fmt: skip
    sens = sw.spec_sensitivities(spec, at=args.at, mode=args.mode)
    files = sw.write_sensitivities(
        sens, args.out, meta={"source": str(args.spec), "spec_hash": spec.hash, "at": args.at}
    )
    print(f"{sens.mode}, status {sw.status_flags(sens.status)}")
    for r in sens.ranked():
        if r["rank"] <= 3:
            e = "-" if r["elasticity"] is None else f"{r['elasticity']:+.3g}"
            print(f"  {r['kpi']:20s} #{r['rank']} {r['parameter']:28s} elasticity {e}")
    print(f"wrote {args.out} ({', '.join(files[:2])}, {len(files) - 2} tornado charts)")
    return 0
