"""Running a sweep into its run directory: chunks, part files, manifest, resume, final table,
summary.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax._io import write_json
from tvsjax._progress import compiling
from tvsjax.kpis import KPI_UNITS
from tvsjax.rundir import RunDir
from tvsjax.sweep.backends import Backend, LocalBackend
from tvsjax.sweep.designs import design_values
from tvsjax.sweep.plots import write_sweep_figures
from tvsjax.sweep.spec import FORMAT_VERSION, SweepSpec, plain_document
from tvsjax.sweep.table import (
    chunk_table,
    columns,
    concat_tables,
    read_table,
    table_format,
    write_table,
)

# --- running a sweep -----------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """What `run_sweep` returns: the run directory, the table (columns), the summary dict."""

    out: Path
    table: dict[str, np.ndarray]
    summary: dict[str, Any]

    @property
    def table_path(self) -> Path:
        return self.out / self.summary["table"]


def _part_path(out: Path, cid: int, fmt: str) -> Path:
    return out / "parts" / f"part-{cid:05d}.{fmt}"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _finished_parts(rd: RunDir, spec: SweepSpec, fmt: str) -> tuple[set[int], dict[int, str],
                                                                     list[str]]:  # fmt: skip
    """Chunks of a resumed run directory whose part files are intact: (ids, {id: sha256},
    names of the damaged parts). A part counts only if its checksum matches the manifest and
    it reads back with the expected rows and columns; a damaged part (torn, garbled, edited)
    is removed so that its chunk is computed again."""
    known = {int(k): v for k, v in rd.manifest.get("part_sha256", {}).items()}
    done, sums, damaged = set(), {}, []
    for cid in range(spec.n_chunks):
        path = _part_path(rd.path, cid, fmt)
        if not path.exists():
            continue
        ok = known.get(cid) == _sha256(path)
        if ok:
            try:
                t = read_table(path)
                n = min(spec.chunk, spec.n - cid * spec.chunk)
                ok = list(t) == columns(spec) and all(len(v) == n for v in t.values())
            except (OSError, ValueError, IndexError, KeyError):
                ok = False
        if ok:
            done.add(cid)
            sums[cid] = known[cid]
        else:
            damaged.append(str(path.relative_to(rd.path)))
            path.unlink()
    return done, sums, damaged


def _manifest_fields(out: Path, spec: SweepSpec, fmt: str, done: set[int],
                     sums: dict[int, str]) -> dict[str, Any]:  # fmt: skip
    return {
        "sweep_format_version": FORMAT_VERSION,
        "spec_hash": spec.hash,
        "n_points": spec.n,
        "chunk": spec.chunk,
        "n_chunks": spec.n_chunks,
        "table_format": fmt,
        "columns": columns(spec),
        "finished_chunks": sorted(done),
        "parts": {str(c): str(_part_path(out, c, fmt).relative_to(out)) for c in sorted(done)},
        "part_sha256": {str(c): sums[c] for c in sorted(done)},
    }


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    *,
    backend: Backend | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    figures: bool = True,
    after_chunk: Callable[[int], None] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep into the run directory `out` (see the module docstring).

    `resume`: continue the sweep in `out` (it must hold the same spec; finished chunks are
    skipped); `force`: replace the directory `out` as a whole;
    neither: `out` must be new or empty (`tvsjax.rundir` errors otherwise).
    `backend`: a `LocalBackend` (default) or `RayBackend` (any `Backend`). Everything that
    can fail on user input (the directory, the spec hash, the Ray address, pyarrow for
    Parquet) fails before any simulation. `after_chunk(cid)` is called after each part file
    is written (tests use it to simulate a kill).
    """
    from tqdm.auto import tqdm

    backend = backend if backend is not None else LocalBackend()
    fmt = table_format(spec.format)
    mode = "resume" if resume else "force" if force else "new"
    rd = RunDir.open(out, kind="sweep", job_hash=spec.hash, mode=mode)
    out = rd.path
    if rd.resumed:
        fmt = rd.manifest.get("table_format", fmt)
        if fmt == "parquet":
            table_format("parquet")  # pyarrow must still be importable
        done, sums, damaged = _finished_parts(rd, spec, fmt)
        for name in damaged:
            print(f"tvsjax sweep: {out / name} is damaged (checksum or contents); it is "
                  "computed again", file=sys.stderr)  # fmt: skip
    else:
        done, sums, damaged = set(), {}, []
    values = design_values(spec)
    try:
        backend.connect()
    except BaseException:
        if not rd.resumed:  # nothing was computed: leave no empty run directory behind
            shutil.rmtree(out, ignore_errors=True)
        raise
    if not (out / "spec.toml").exists():
        import tomli_w

        rd.write_text(
            "spec.toml",
            f"# sweep spec from {spec.source}, hash {spec.hash}\n"
            + tomli_w.dumps(plain_document(spec.document)),
        )
    rd.update(**_manifest_fields(out, spec, fmt, done, sums))
    jobs = [
        (cid, values[cid * spec.chunk : (cid + 1) * spec.chunk])
        for cid in range(spec.n_chunks)
        if cid not in done
    ]
    t0 = time.perf_counter()
    n_new = 0
    if jobs:
        try:
            if progress:
                compiling(f"the sweep's chunk function ({backend.name} backend)", spec.chunk)
            backend.start(spec)
            t_run = time.perf_counter()
            with tqdm(
                total=spec.n,
                initial=spec.n - sum(len(v) for _, v in jobs),
                unit="pt",
                desc=f"sweep ({backend.name})",
                disable=not progress,
            ) as bar:
                for cid, kp, st in backend.map(jobs):
                    tab = chunk_table(spec, cid, values[cid * spec.chunk :][: len(st)], kp, st)
                    part = _part_path(out, cid, fmt)
                    write_table(part, tab, fmt)
                    sums[cid] = _sha256(part)
                    done.add(cid)
                    rd.update(**_manifest_fields(out, spec, fmt, done, sums))
                    n_new += len(st)
                    bar.update(len(st))
                    if after_chunk is not None:
                        after_chunk(cid)
            run_s = time.perf_counter() - t_run
        finally:
            backend.close()
    else:
        run_s = 0.0
    total_s = time.perf_counter() - t0
    table = concat_tables([read_table(_part_path(out, c, fmt)) for c in range(spec.n_chunks)])
    table_name = f"results.{fmt}"
    write_table(out / table_name, table, fmt)
    fig_files = write_sweep_figures(spec, table, out / "figures") if figures else []
    counts: dict[str, int] = {}
    for flags in table["status_flags"]:
        for f in str(flags).split("|"):
            counts[f] = counts.get(f, 0) + 1
    summary = _summary(
        spec,
        backend,
        table_name,
        counts,
        fig_files,
        {
            "compile_s": backend.compile_s,
            "run_s": run_s,
            "total_s": total_s,
            "points_this_session": n_new,
            "recomputed_parts": damaged,
            "points_per_s": n_new / run_s if run_s > 0 else None,
            "note": "run_s excludes compilation (compile_s: slowest worker)",
        },
    )
    write_json(out / "summary.json", summary)
    rd.finish()
    return SweepResult(out=out, table=table, summary=summary)


def _summary(spec, backend, table_name, counts, fig_files, timing) -> dict[str, Any]:
    import jax

    from tvsjax._version import __version__

    return {
        "tvsjax_version": __version__,
        "jax_version": jax.__version__,
        "source": spec.source,
        "spec": "spec.toml",
        "spec_hash": spec.hash,
        "design": spec.design,
        "n_points": spec.n,
        "chunk": spec.chunk,
        "n_chunks": spec.n_chunks,
        "duration_s": spec.job.simulation.duration,
        "run": spec.job.runs[0].name,
        "parameters": [dataclasses.asdict(p) for p in spec.parameters],
        "kpis": {k: KPI_UNITS[k] for k in spec.kpis},
        "table": table_name,
        "status_counts": counts,
        "backend": backend.describe(),
        "timing": timing,
        "figures": fig_files,
    }
