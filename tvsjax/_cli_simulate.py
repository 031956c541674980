"""`tvsjax simulate` and `tvsjax config`: closed-loop runs from a TOML job into a run directory.

    tvsjax simulate [JOB.toml] --out DIR [--compare-baseline] [--chunk N] [--force]
    tvsjax simulate --manoeuvre step_steer --speed 12 --arg steer_deg=30 --out DIR
    tvsjax config show [--out FILE] [--resolved]      the default job as TOML
    tvsjax config check JOB.toml                      validate a job, list its runs

The run directory:

- `config.toml`: the resolved job (products expanded, defaults filled in); passing it back to
  `tvsjax simulate` reproduces the runs.
- `summary.json`: per run its name, kind, builder arguments, overrides, status (code and flag
  names) and every KPI with its unit, for the TV controller and (`--compare-baseline`) the
  no-TV `equal` allocation; plus timings, the package and JAX versions, and the units of the
  time-series columns.
- `timeseries/<name>.csv` (and `timeseries/baseline/<name>.csv`): t and every `Trace` field,
  per-wheel fields as `<field>_fl`, `_fr`, `_rl`, `_rr`, up to the manoeuvre's end.
- `figures/<name>/*.png`: `tvsjax.plots.all_figures`; with `--compare-baseline` the path and
  yaw-rate figures overlay TV and no-TV.

Nothing is written until the job has been validated and simulated; the directory is assembled
under a temporary name next to `--out` and renamed into place at the end, so a failed or
interrupted command leaves nothing behind. An existing non-empty `--out` is refused unless
`--force` (then it is replaced as a whole).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import io
import os
import shlex
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax._errors import UserError

WHEEL_SUFFIXES = ("fl", "fr", "rl", "rr")

TIMESERIES_UNITS = {
    "t": "s",
    "x": "m",
    "y": "m",
    "psi": "rad",
    "vx": "m/s",
    "vy": "m/s",
    "r": "rad/s",
    "ax": "m/s^2",
    "ay": "m/s^2",
    "distance": "m",
    "steer_wheel": "rad",
    "delta": "rad",
    "r_ref": "rad/s",
    "r_des": "rad/s",
    "torque": "N*m",
    "lb": "N*m",
    "ub": "N*m",
    "fz": "N",
    "fx": "N",
    "fy": "N",
    "alpha": "rad",
    "slip": "-",
    "utilisation": "-",
    "power": "W",
    "energy": "J",
    "pedal": "-",
    "brake_pressure": "MPa",
    "target_speed": "m/s",
    "alloc_status": "-",
}
"""Unit of each `Trace` field in the CSV files (per-wheel columns share their field's unit)."""

BASELINE = "equal"
"""The no-torque-vectoring allocation run by `--compare-baseline`."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="closed-loop simulation of the PER22 car and TV controller on manoeuvres",
        description="Simulate a batch of manoeuvres (a TOML job; without one, the default "
        "PER22 batch: constant-velocity turns at 9, 15 and 21 m/s, step steer, skidpad, "
        "acceleration and braking) in one compiled, vectorised call per chunk, and write a "
        "run directory with the resolved config, summary.json (KPIs and statuses), CSV time "
        "series and PNG figures. Write a job to edit with 'tvsjax config show --out job.toml'.",
    )
    p.add_argument("config", nargs="?", type=Path, help="TOML job file (default: PER22 batch)")
    p.add_argument("--out", required=True, type=Path, help="run directory to create")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out directory")
    p.add_argument(
        "--compare-baseline",
        action="store_true",
        help="also run every scenario without torque vectoring (pedal torque split equally, "
        "same limits) and put both in the summary and figures",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=None,
        metavar="N",
        help="simulate N scenarios per compiled call (the last chunk is padded, so it "
        "compiles once); default: the whole batch in one call",
    )
    p.add_argument(
        "--manoeuvre",
        metavar="KIND",
        help="quick run: replace the job's scenarios by one manoeuvre of this kind "
        "(a key of tvsjax.manoeuvres.BUILDERS), with --speed and --arg",
    )
    p.add_argument("--speed", type=float, help="quick run: the manoeuvre's speed [m/s]")
    p.add_argument(
        "--arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="quick run: a builder argument of --manoeuvre (VALUE in TOML syntax; a list "
        "like [6, 9] makes one run per value); repeatable",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a job value, e.g. car.mass=310, controller.p_gain=20, "
        "simulation.delay=0.022, scenario.duration=5 (every scenario); repeatable",
    )
    p.add_argument(
        "--max-figures",
        type=int,
        default=20,
        metavar="N",
        help="write figures for the first N runs only (default 20; 0: none)",
    )
    p.add_argument("--no-timeseries", action="store_true", help="do not write the CSV files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    c = subparsers.add_parser(
        "config",
        help="write out or check a simulation job (TOML)",
        description="Print or write the default simulation job (commented TOML), or validate "
        "a job file without running it.",
    )
    sub = c.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    sub.required = True
    s = sub.add_parser(
        "show",
        help="print (or write) the default PER22 simulation job",
        description="The default job as commented TOML, to edit and pass to 'tvsjax "
        "simulate'. --resolved prints the fully expanded form that run directories store.",
    )
    s.add_argument("--out", type=Path, help="write to this file instead of printing")
    s.add_argument("--resolved", action="store_true", help="expanded form, no comments")
    s.set_defaults(func=_config_show)
    k = sub.add_parser(
        "check",
        help="validate a simulation job and list its runs",
        description="Parse and validate a job (every key, range and manoeuvre) without "
        "simulating; exits 2 with a message naming the bad key.",
    )
    k.add_argument("config", type=Path, help="TOML job file")
    k.set_defaults(func=_config_check)


# --- the job from the command line -------------------------------------------------------------


def _toml_value(text: str) -> Any:
    """A command-line value in TOML syntax (`12`, `[6, 9]`, `true`); anything else is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _key_value(item: str, flag: str) -> tuple[str, Any]:
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise UserError(f"{flag} {item!r}: expected KEY=VALUE")
    return key, _toml_value(value.strip())


def job_document(args) -> tuple[dict[str, Any], str]:
    """The job document from the positional config (or the default) and the quick-run
    options; returns (document, source name for messages)."""
    from tvsjax import config as _cfg

    if args.config is not None:
        doc, source = _cfg.load_document(args.config), str(args.config)
    else:
        doc, source = _cfg.default_document(), "default config"
    if args.manoeuvre is None:
        if args.speed is not None or args.arg:
            raise UserError("--speed and --arg need --manoeuvre KIND")
    else:
        table: dict[str, Any] = {"kind": args.manoeuvre}
        if args.speed is not None:
            table["speed"] = args.speed
        for item in args.arg:
            k, v = _key_value(item, "--arg")
            table[k] = v
        doc["scenario"] = [table]
        source += f" with --manoeuvre {args.manoeuvre}"
    for item in args.set:
        k, v = _key_value(item, "--set")
        section, dot, name = k.partition(".")
        if not dot or not name:
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        if section == "scenario":
            tables = doc.get("scenario")
            if not isinstance(tables, list):
                raise UserError(f"--set {item!r}: the job has no [[scenario]] tables")
            for t in tables:
                if isinstance(t, dict):
                    t[name] = v
        elif section in ("simulation", "car", "controller", "driver"):
            table = doc.setdefault(section, {})
            if not isinstance(table, dict):
                raise UserError(f"--set {item!r}: [{section}] is not a table in {source}")
            if section != "simulation":
                table = _cfg._flatten(table)
                doc[section] = table
            table[name] = v
        else:
            raise UserError(
                f"--set {item!r}: unknown section {section!r}; allowed: simulation, car, "
                "controller, driver, scenario"
            )
    if args.set:
        source += " with --set"
    return doc, source


# --- running ------------------------------------------------------------------------------------


@dataclasses.dataclass
class BatchResult:
    """Host (NumPy) results of one allocation over the whole batch: `trace` (a `Trace` with a
    leading run axis), `kpis` {name: (N,)}, `status` (N,) int `Status` flags, timings [s]."""

    allocation: str
    trace: Any
    kpis: dict[str, np.ndarray]
    status: np.ndarray
    first_chunk_s: float
    total_s: float
    chunk: int
    n_chunks: int


def run_batch(scenarios, sim_config, n: int, chunk: int | None = None, bar=None) -> BatchResult:
    """Simulate `n` stacked scenarios in chunks of `chunk` (default: all at once); every chunk
    is one `simulate_batch` call of the same shape (the last one padded by repeating the last
    scenario), so the batch compiles once. `bar`: an optional tqdm bar advanced per run."""
    import jax

    from tvsjax.simulate import simulate_batch

    size = n if chunk is None else max(1, min(chunk, n))
    parts = []
    t0 = time.perf_counter()
    first = None
    n_chunks = 0
    for start in range(0, n, size):
        idx = np.minimum(np.arange(start, start + size), n - 1)
        part = scenarios if size == n else jax.tree.map(lambda a, idx=idx: a[idx], scenarios)
        res = simulate_batch(part, sim_config)
        host = jax.device_get((res.trace, res.kpis, res.status))
        valid = min(size, n - start)
        parts.append(jax.tree.map(lambda a, valid=valid: np.asarray(a)[:valid], host))
        n_chunks += 1
        if first is None:
            first = time.perf_counter() - t0
        if bar is not None:
            bar.update(valid)
    total = time.perf_counter() - t0
    trace, kpis, status = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return BatchResult(
        allocation=sim_config.allocation.value,
        trace=trace,
        kpis=kpis,
        status=status,
        first_chunk_s=first,
        total_s=total,
        chunk=size,
        n_chunks=n_chunks,
    )


def run_job(cfg, *, compare_baseline=False, chunk=None, progress=True) -> dict[str, Any]:
    """Build and simulate a validated `tvsjax.config.Config`; returns {"results": [TV result,
    baseline result?], "build_s": s, "x64": bool}. The Python form of `tvsjax simulate`
    without the writing."""
    import jax
    from tqdm.auto import tqdm

    from tvsjax import config as _cfg
    from tvsjax.controller import Allocation

    if compare_baseline and cfg.simulation.allocation == BASELINE:
        raise UserError(
            "--compare-baseline: the job's simulation.allocation is already 'equal' (the "
            "no-TV baseline); set it to 'differentiable' or 'exact'"
        )
    ctx = jax.enable_x64(True) if cfg.simulation.x64 else contextlib.nullcontext()
    with ctx:
        t0 = time.perf_counter()
        job = _cfg.build_job(cfg)
        build_s = time.perf_counter() - t0
        configs = [job.sim_config]
        if compare_baseline:
            configs.append(dataclasses.replace(job.sim_config, allocation=Allocation.EQUAL))
        n = len(job.names)
        results = []
        with tqdm(total=n * len(configs), unit="run", desc="simulate", disable=not progress) as bar:
            for sc in configs:
                bar.set_postfix_str(sc.allocation.value)
                results.append(run_batch(job.scenarios, sc, n, chunk, bar))
        x64 = bool(jax.config.jax_enable_x64)
    return {"results": results, "build_s": build_s, "x64": x64}


# --- writing ------------------------------------------------------------------------------------


def _status_names(code: int) -> list[str]:
    from tvsjax.simulate import Status

    names = [f.name for f in Status if f.value and (code & f.value)]
    return names or ["OK"]


def _kpi_block(res: BatchResult, i: int) -> dict[str, Any]:
    from tvsjax.kpis import KPI_NAMES, KPI_UNITS

    code = int(res.status[i])
    kpis = {}
    for k in KPI_NAMES:
        v = float(res.kpis[k][i])
        kpis[k] = {"value": v if np.isfinite(v) else None, "unit": KPI_UNITS[k]}
    return {
        "allocation": res.allocation,
        "status": {"code": code, "flags": _status_names(code)},
        "kpis": kpis,
    }


def _lane(trace, i: int, t_end: float):
    import jax

    keep = np.asarray(trace.t[i]) <= t_end + 1e-6
    return jax.tree.map(lambda a: np.asarray(a[i])[keep], trace)


def timeseries_csv(tr) -> str:
    """CSV text of one run's `Trace` (no batch axis): t first, per-wheel fields suffixed."""
    cols, names = [], []
    for f in dataclasses.fields(tr):
        a = np.asarray(getattr(tr, f.name), dtype=float)
        if a.ndim == 2:
            for w, suf in enumerate(WHEEL_SUFFIXES):
                cols.append(a[:, w])
                names.append(f"{f.name}_{suf}")
        else:
            cols.append(a)
            names.append(f.name)
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack(cols), fmt="%.7g", delimiter=",", header=",".join(names),
               comments="")  # fmt: skip
    return buf.getvalue()


def _figures(name: str, tr, base_tr, outdir: Path) -> list[str]:
    from tvsjax import plots

    outdir.mkdir(parents=True, exist_ok=True)
    files = plots.all_figures(name, tr, outdir)
    if base_tr is not None:
        runs = [("TV", tr), ("no TV (equal)", base_tr)]
        plots.path(runs, outdir / "path.png")
        plots.yaw_rate(runs, outdir / "yaw_rate.png")
    return files


def _new_dir(path: Path) -> None:
    mode = 0o777 & ~_umask()
    os.chmod(path, mode)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_out_dir(out: Path, force: bool) -> None:
    """Refuse an --out that is a file, or a non-empty directory without --force."""
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise UserError(f"--out {out}: exists and is not a directory")
        if any(out.iterdir()) and not force:
            raise UserError(
                f"--out {out}: directory exists and is not empty; choose another or pass --force "
                "to replace it"
            )


def write_run_dir(out: Path, cfg, run: dict[str, Any], *, max_figures: int = 20,
                  timeseries: bool = True, progress: bool = True, command: str = "",
                  force: bool = False) -> dict[str, Any]:  # fmt: skip
    """Write the run directory of `run_job`'s result (see the module docstring) atomically:
    assembled under a temporary name next to `out`, then renamed into place. Returns the
    summary dict."""
    import jax
    from tqdm.auto import tqdm

    from tvsjax import config as _cfg
    from tvsjax._io import write_json, write_text
    from tvsjax._version import __version__
    from tvsjax.kpis import KPI_UNITS

    check_out_dir(out, force)
    t0 = time.perf_counter()
    results = run["results"]
    tv = results[0]
    base = results[1] if len(results) > 1 else None
    created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _new_dir(tmp)
        header = (
            f"Resolved simulation job, written by tvsjax {__version__} on {created}\n"
            f"from {cfg.source}. Run it again with: tvsjax simulate config.toml --out DIR"
        )
        write_text(tmp / "config.toml", _cfg.dump_config(cfg, header=header))
        runs_out = []
        figures = []
        n = len(cfg.runs)
        with tqdm(total=n, unit="run", desc="write", disable=not progress) as bar:
            for i, r in enumerate(cfg.runs):
                entry: dict[str, Any] = {
                    "name": r.name,
                    "kind": r.kind,
                    "args": dict(r.args),
                    "seed": r.seed,
                    "duration": r.duration,
                }
                ov = {s: dict(getattr(r, s)) for s in ("car", "controller", "driver")}
                if any(ov.values()):
                    entry["overrides"] = {k: v for k, v in ov.items() if v}
                entry.update(_kpi_block(tv, i))
                if base is not None:
                    entry["baseline"] = _kpi_block(base, i)
                runs_out.append(entry)
                tr = _lane(tv.trace, i, r.duration)
                btr = None if base is None else _lane(base.trace, i, r.duration)
                if timeseries:
                    write_text(tmp / "timeseries" / f"{r.name}.csv", timeseries_csv(tr))
                    if btr is not None:
                        write_text(tmp / "timeseries" / "baseline" / f"{r.name}.csv",
                                   timeseries_csv(btr))  # fmt: skip
                if i < max_figures:
                    _figures(r.name, tr, btr, tmp / "figures" / r.name)
                    figures.append(r.name)
                bar.update(1)
        counts: dict[str, int] = {}
        for e in runs_out:
            for f in e["status"]["flags"]:
                counts[f] = counts.get(f, 0) + 1
        timing = {"build_s": run["build_s"]}
        for res in results:
            timing[res.allocation] = {
                "first_chunk_s": res.first_chunk_s,
                "first_chunk_note": "includes compilation",
                "total_s": res.total_s,
                "chunk": res.chunk,
                "n_chunks": res.n_chunks,
            }
        timing["write_s"] = time.perf_counter() - t0
        summary = {
            "tvsjax_version": __version__,
            "jax_version": jax.__version__,
            "backend": jax.default_backend(),
            "created": created,
            "command": command,
            "source": cfg.source,
            "config": "config.toml",
            "simulation": {**dataclasses.asdict(cfg.simulation), "x64_effective": run["x64"]},
            "n_runs": n,
            "allocations": [res.allocation for res in results],
            "status_counts": counts,
            "timing": timing,
            "kpi_units": dict(KPI_UNITS),
            "timeseries": "timeseries/<name>.csv" if timeseries else None,
            "timeseries_units": TIMESERIES_UNITS,
            "figures": figures,
            "runs": runs_out,
        }
        write_json(tmp / "summary.json", summary)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _move_into_place(tmp: Path, out: Path) -> None:
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rename(out, old / out.name)
        try:
            os.rename(tmp, out)
        except BaseException:
            os.rename(old / out.name, out)
            raise
        finally:
            shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)


# --- commands -----------------------------------------------------------------------------------


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _simulate(args) -> int:
    from tvsjax import config as _cfg

    if args.chunk is not None and args.chunk < 1:
        raise UserError(f"--chunk must be >= 1, got {args.chunk}")
    if args.max_figures < 0:
        raise UserError(f"--max-figures must be >= 0, got {args.max_figures}")
    check_out_dir(args.out, args.force)
    doc, source = job_document(args)
    cfg = _cfg.parse_config(doc, source)
    progress = not args.no_progress
    print(
        f"{len(cfg.runs)} run(s), {cfg.simulation.duration:g} s, allocation "
        f"{cfg.simulation.allocation}" + (" + equal (baseline)" if args.compare_baseline else ""),
        file=sys.stderr,
    )
    run = run_job(cfg, compare_baseline=args.compare_baseline, chunk=args.chunk,
                  progress=progress)  # fmt: skip
    command = shlex.join(["tvsjax", "simulate", *_argv_tail(args)])
    summary = write_run_dir(args.out, cfg, run, max_figures=args.max_figures,
                            timeseries=not args.no_timeseries, progress=progress,
                            command=command, force=args.force)  # fmt: skip
    cols = ("yaw_rms", "ay_steady", "beta_peak", "energy")
    w = max(12, *(len(e["name"]) for e in summary["runs"]))
    print(f"{'run':{w}s} {'status':18s} " + " ".join(f"{c:>10s}" for c in cols))
    for e in summary["runs"]:
        for label, block in [("", e)] + ([("  no TV", e["baseline"])] if "baseline" in e else []):
            vals = " ".join(f"{_fmt(block['kpis'][c]['value']):>10s}" for c in cols)
            flags = ",".join(block["status"]["flags"])
            print(f"{label or e['name']:{w}s} {flags:18s} {vals}")
    print(f"wrote {args.out} ({summary['n_runs']} runs; summary.json, config.toml)")
    return 0


def _argv_tail(args) -> list[str]:
    out = [] if args.config is None else [str(args.config)]
    out += ["--out", str(args.out)]
    if args.compare_baseline:
        out.append("--compare-baseline")
    if args.chunk is not None:
        out += ["--chunk", str(args.chunk)]
    if args.manoeuvre:
        out += ["--manoeuvre", args.manoeuvre]
    if args.speed is not None:
        out += ["--speed", f"{args.speed:g}"]
    for a in args.arg:
        out += ["--arg", a]
    for s in args.set:
        out += ["--set", s]
    return out


def _config_show(args) -> int:
    from tvsjax import config as _cfg
    from tvsjax._io import write_text

    text = _cfg.dump_config(_cfg.default_config()) if args.resolved else _cfg.DEFAULT_TOML
    if args.out is None:
        sys.stdout.write(text)
    else:
        if args.out.is_dir():
            raise UserError(f"--out {args.out}: is a directory; give a file name")
        write_text(args.out, text)
        print(f"wrote {args.out}")
    return 0


def _config_check(args) -> int:
    from tvsjax import config as _cfg

    cfg = _cfg.load_config(args.config)
    s = cfg.simulation
    print(f"{args.config}: valid; {len(cfg.runs)} run(s), {s.duration:g} s, {s.allocation}")
    for r in cfg.runs:
        desc = ", ".join(f"{k}={v}" for k, v in r.args.items())
        print(f"  {r.name}: {r.kind}({desc})")
    return 0
