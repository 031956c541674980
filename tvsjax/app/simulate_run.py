"""The run directory of a simulation job (what `tvsjax simulate` writes).

- `manifest.json`: kind "simulate", the job hash and provenance (`tvsjax.rundir`).
- `config.toml`: the resolved job (products expanded, defaults filled in); passing it back to
  `tvsjax simulate` reproduces the runs.
- `summary.json`: per run its name, kind, builder arguments, overrides, status (code and flag
  names) and every KPI with its unit, for the TV controller and (baseline comparison) the
  no-TV `equal` allocation; plus timings, the package and JAX versions, and the units of the
  time-series columns.
- `timeseries/<name>.csv` (and `timeseries/baseline/<name>.csv`): t and every `Trace` field,
  per-wheel fields as `<field>_fl`, `_fr`, `_rl`, `_rr`, up to the manoeuvre's end.
- `figures/<name>/*.png`: `tvsjax.app.figures.all_figures`; with a baseline the path and yaw-rate
  figures overlay TV and no-TV.

The directory is a staged `RunDir`: opened (and so validated) before anything is simulated,
assembled under a temporary name and renamed into place at the end, so a failed or
interrupted job leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax.batch import BatchResult, JobResult
from tvsjax.rundir import RunDir

__all__ = [
    "TIMESERIES_UNITS",
    "WHEEL_SUFFIXES",
    "job_hash",
    "open_run_dir",
    "timeseries_csv",
    "write_run_dir",
]

WHEEL_SUFFIXES = ("fl", "fr", "rl", "rr")

from tvsjax.kpis import TRACE_UNITS as TIMESERIES_UNITS  # noqa: E402  (one table, with Trace)


def job_hash(cfg) -> str:
    """SHA-256 of the resolved job (`tvsjax.config.dump_config`): equal jobs, equal hashes."""
    from tvsjax import config as _cfg

    return hashlib.sha256(_cfg.dump_config(cfg).encode()).hexdigest()


def open_run_dir(out: str | os.PathLike, cfg, *, force: bool = False) -> RunDir:
    """Open the staged run directory of `cfg` at `out`: validated now, before simulating
    (`RunDirExists`, `NotARunDir`, `RunDirNotWritable` otherwise)."""
    return RunDir.staged(out, kind="simulate", job_hash=job_hash(cfg), force=force)


def _status_names(code: int) -> list[str]:
    from tvsjax.simulate import Status

    names = [f.name for f in Status if f.value and (code & f.value)]
    return names or ["OK"]


def _kpi_block(res: BatchResult, i: int, kind: str) -> dict[str, Any]:
    """Status and KPIs of run `i`: every KPI with its value (None if not finite), unit and
    whether it means anything for a `kind` manoeuvre (`tvsjax.kpis.applies`)."""
    from tvsjax.kpis import KPI_NAMES, KPI_UNITS, applies

    code = int(res.status[i])
    values = {k: float(res.kpis[k][i]) for k in KPI_NAMES}
    kpis = {}
    for k in KPI_NAMES:
        v = values[k]
        kpis[k] = {"value": v if np.isfinite(v) else None, "unit": KPI_UNITS[k],
                   "applies": applies(k, kind, values)}  # fmt: skip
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
    from tvsjax.app import figures as plots

    outdir.mkdir(parents=True, exist_ok=True)
    files = plots.all_figures(name, tr, outdir)
    if base_tr is not None:
        runs = [("TV", tr), ("no TV (equal)", base_tr)]
        plots.path(runs, outdir / "path.png")
        plots.yaw_rate(runs, outdir / "yaw_rate.png")
    return files


def write_run_dir(rd: RunDir, cfg, run: JobResult, *, max_figures: int = 20,
                  timeseries: bool = True, progress: bool = True,
                  command: str = "") -> dict[str, Any]:  # fmt: skip
    """Write `run_job`'s result into the staged run directory `rd` (from `open_run_dir`) and
    move it into place (see the module docstring). Returns the summary dict. On any error the
    staged directory is removed and nothing reaches the target."""
    import jax
    from tqdm.auto import tqdm

    from tvsjax import config as _cfg
    from tvsjax._version import __version__
    from tvsjax.kpis import KPI_UNITS

    with rd:
        t0 = time.perf_counter()
        results = run.results
        tv = results[0]
        base = results[1] if len(results) > 1 else None
        created = rd.manifest["provenance"]["created"]
        tmp = rd.path
        header = (
            f"Resolved simulation job, written by tvsjax {__version__} on {created}\n"
            f"from {cfg.source}. Run it again with: tvsjax simulate config.toml --out DIR"
        )
        rd.write_text("config.toml", _cfg.dump_config(cfg, header=header))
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
                entry.update(_kpi_block(tv, i, r.kind))
                if base is not None:
                    entry["baseline"] = _kpi_block(base, i, r.kind)
                runs_out.append(entry)
                tr = _lane(tv.trace, i, r.duration)
                btr = None if base is None else _lane(base.trace, i, r.duration)
                if timeseries:
                    rd.write_text(Path("timeseries") / f"{r.name}.csv", timeseries_csv(tr))
                    if btr is not None:
                        rd.write_text(Path("timeseries") / "baseline" / f"{r.name}.csv",
                                      timeseries_csv(btr))  # fmt: skip
                if i < max_figures:
                    _figures(r.name, tr, btr, tmp / "figures" / r.name)
                    figures.append(r.name)
                bar.update(1)
        counts: dict[str, int] = {}
        for e in runs_out:
            for f in e["status"]["flags"]:
                counts[f] = counts.get(f, 0) + 1
        timing: dict[str, Any] = {"build_s": run.build_s}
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
            "simulation": {**dataclasses.asdict(cfg.simulation), "x64_effective": run.x64},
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
        rd.write_json("summary.json", summary)
        rd.finish(command=command)
    return summary
