"""`tvsjax report RUN_DIR`: one self-contained HTML page and a Markdown file per run directory.

For a run directory of `tvsjax simulate`, `tvsjax tune`, `tvsjax sweep` or `tvsjax sensitivity`
(recognised by its files, `detect`), `build` collects the document as a list of blocks
(headings, paragraphs, tables, figures); `to_html` renders them as ONE HTML file with the
figures embedded as base64 PNG (it opens anywhere, mails as one file), `to_markdown` as Markdown
whose figures are PNG files next to it. `write_report` writes `report.html`, `report.md` and
`figures/*.png` into `RUN_DIR/report/` (or `out`), assembled in a temporary directory and
renamed into place; an existing report is replaced only with `force`.

What a report holds:

- simulate: provenance (versions, command, settings, timings), the status legend with the
  counts, an overview "did TV help, where, at what energy cost": per scenario TV vs no TV
  (`--compare-baseline`) for yaw-rate error, lateral acceleration, speed held and energy,
  with deltas; per scenario every KPI with unit, TV, no TV, Δ and Δ % (KPIs that do not apply
  to the manoeuvre, `tvsjax.kpis.applies`, as n/a), and the figures an engineer expects,
  drawn again from the CSV time series: path with its reference path (skidpad circle, lane
  change), speed vs target, yaw rate vs reference, g-g, understeer (steer vs a_y), power and
  energy, torques with bounds, tire utilisation; and the torque-vectoring yaw-moment
  authority diagram of the run's controller (`tvsjax.app.authority`).
- tune: the verdict in words (lower objective is better), objectives baseline vs tuned per
  set and allocator, per-scenario tables, every changed controller value under PER's names
  with unit, the spline before/after, the run's own figures, and the next step (export).
- sweep: provenance, the swept parameters with ranges and units, status counts and legend,
  KPI statistics (min, median, max, over the OK points), sensitivities when present, and
  the sweep's figures.
- sensitivity: the point, its KPI values and status, the ranked elasticities, the figures.

Missing optional files (no time series, no baseline, no figures, an unfinished tuning run)
are said in the report, never an error; a directory that is none of the three is a
`UserError`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from tvsjax._errors import UserError
from tvsjax._io import write_json, write_text
from tvsjax.app.report.document import (
    Heading,
    Image,
    Para,
    Report,
    Table,
    cell,
    fmt,
    to_html,
    to_markdown,
)
from tvsjax.app.report.reading import CsvTrace, detect
from tvsjax.app.report.simulate_run import simulate_report
from tvsjax.app.report.sweep_run import sensitivity_report, sweep_report
from tvsjax.app.report.tune_run import tune_report

KINDS = ("simulate", "tune", "sweep", "sensitivity")

__all__ = [
    "KINDS",
    "CsvTrace",
    "Heading",
    "Image",
    "Para",
    "Report",
    "Table",
    "build",
    "detect",
    "fmt",
    "to_html",
    "to_markdown",
    "write_report",
]


def build(run_dir: str | os.PathLike, *, authority: bool = True, max_runs: int = 20) -> Report:
    """The report of `run_dir` as blocks (see the module docstring). `authority`: compute the
    yaw-moment authority diagram for a simulate run (one compiled allocator batch);
    `max_runs`: draw per-scenario figures for the first `max_runs` scenarios."""
    d = Path(run_dir)
    kind = detect(d)
    rep = Report(f"tvsjax {kind} report: {d.resolve().name}", kind, str(d.resolve()), [])
    if kind == "simulate":
        simulate_report(d, rep, authority=authority, max_runs=max_runs)
    elif kind == "tune":
        tune_report(d, rep)
    elif kind == "sweep":
        sweep_report(d, rep)
    else:
        sensitivity_report(d, rep)
    _manifest(d, rep)
    return rep


def _manifest(d: Path, rep: Report) -> None:
    """The run directory's `tvsjax.rundir` manifest (kind, job hash, dates, provenance)."""
    from tvsjax.rundir import read_manifest

    m = read_manifest(d)
    if m is None:
        return
    rows = []
    for k, v in m.items():
        if isinstance(v, dict):
            rows += [[f"{k}: {kk}", fmt(vv) if not isinstance(vv, str) else vv]
                     for kk, vv in v.items() if not isinstance(vv, (dict, list))]  # fmt: skip
        elif not isinstance(v, list):
            rows.append([k, "–" if v is None else (v if isinstance(v, str) else fmt(v))])
    rep.add(Heading(2, "Run directory manifest"))
    rep.add(Table(["item", "value"], rows, "manifest.json (tvsjax.rundir)"))


def write_report(run_dir: str | os.PathLike, out: str | os.PathLike | None = None, *,
                 force: bool = False, authority: bool = True,
                 max_runs: int = 20) -> list[Path]:  # fmt: skip
    """Build the report of `run_dir` and write `report.html`, `report.md`, `figures/*.png`
    and `report.json` (the tables, machine-readable) into `out` (default `RUN_DIR/report`).
    An existing non-empty `out` is replaced only with `force`. Returns the HTML and Markdown
    paths."""
    d = Path(run_dir)
    out = Path(out) if out is not None else d / "report"
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UserError(f"{out}: report exists; pass --force to replace it")
    rep = build(d, authority=authority, max_runs=max_runs)
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        write_text(tmp / "report.html", to_html(rep))
        write_text(tmp / "report.md", to_markdown(rep))
        for b in rep.blocks:
            if isinstance(b, Image):
                (tmp / "figures").mkdir(exist_ok=True)
                with open(tmp / "figures" / b.name, "wb") as fh:
                    fh.write(b.png)
        write_json(tmp / "report.json", _json_blocks(rep))
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, old / out.name)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / "report.html", out / "report.md"]


def _json_blocks(rep: Report) -> dict[str, Any]:
    tables = []
    section = ""
    for b in rep.blocks:
        if isinstance(b, Heading):
            section = b.text
        elif isinstance(b, Table):
            tables.append({"section": section, "caption": b.caption, "columns": b.columns,
                           "rows": [[cell(c)[0] for c in r] for r in b.rows]})  # fmt: skip
    return {"title": rep.title, "kind": rep.kind, "run_dir": rep.run_dir, "tables": tables}
