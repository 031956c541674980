"""The report of a `tvsjax sweep` run directory (summary.json, results table, figures)."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tvsjax.app.report.document import (
    Heading,
    Para,
    Report,
    Table,
    embed_pngs,
    fmt,
    status_legend_table,
)
from tvsjax.app.report.reading import load_json


def _read_sweep_table(d: Path, name: str | None) -> dict[str, np.ndarray] | None:
    cands = [d / name] if name else []
    cands += [d / "results.csv", d / "results.parquet"]
    for p in cands:
        if not p.is_file():
            continue
        if p.suffix == ".csv":
            with open(p, encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
            if not rows:
                return {}
            out = {}
            for k in rows[0]:
                col = [r[k] for r in rows]
                try:
                    out[k] = np.asarray([float(x) if x != "" else np.nan for x in col])
                except ValueError:
                    out[k] = np.asarray(col, dtype=object)
            return out
        try:
            import pyarrow.parquet as pq
        except ImportError:
            continue
        t = pq.read_table(p)
        return {c: np.asarray(t.column(c).to_pylist()) for c in t.column_names}
    return None


def sweep_report(d: Path, rep: Report) -> None:
    s = load_json(d / "summary.json")
    man = load_json(d / "manifest.json") or {}
    if not isinstance(s, dict):
        done = len(man.get("parts", man.get("done", []))) if isinstance(man, dict) else 0
        rep.add(Para(f"This sweep has not finished (no summary.json; {done} chunk(s) done): "
                     f"continue it with 'tvsjax sweep SPEC --out {d} --resume'.",
                     "verdict-fail"))  # fmt: skip
        s = {}
    rep.add(Heading(2, "Provenance"))
    keys = ("tvsjax_version", "jax_version", "source", "spec", "spec_hash", "design",
            "n_points", "chunk", "n_chunks", "duration_s", "run", "table")  # fmt: skip
    rows = [[k, fmt(s[k]) if not isinstance(s[k], str) else s[k]] for k in keys if k in s]
    for k, v in (s.get("timing") or {}).items():
        rows.append([f"timing: {k}", fmt(v) if not isinstance(v, str) else v])
    be = s.get("backend")
    if isinstance(be, Mapping):
        rows.append(["backend", ", ".join(f"{k}={v}" for k, v in be.items()
                                           if not isinstance(v, (dict, list)))])  # fmt: skip
    rep.add(Table(["item", "value"], rows))
    params = s.get("parameters") or []
    if params:
        rep.add(Heading(2, "Swept parameters"))
        cols = ["name", "min", "max", "unit", "scale", "points"]
        rows = []
        for p in params:  # dataclasses.asdict(tvsjax.sweep.Parameter)
            lo, hi = p.get("lo", p.get("min")), p.get("hi", p.get("max"))
            rows.append([p.get("name"), fmt(lo), fmt(hi), p.get("unit") or "",
                         p.get("scale", ""), fmt(p.get("points"))])  # fmt: skip
        rep.add(Table(cols, rows))
    rep.add(Heading(2, "Statuses"))
    counts = s.get("status_counts") or {}
    rep.add(status_legend_table({"points": counts}))
    table = _read_sweep_table(d, s.get("table"))
    kpis = s.get("kpis") or {}
    rep.add(Heading(2, "KPIs over the design"))
    if table is None:
        rep.add(Para("No results table in this run directory.", "note"))
    elif table:
        st = table.get("status")
        ok = np.ones(len(next(iter(table.values()))), bool) if st is None else (st == 0)
        rows = []
        for k, u in kpis.items():
            if k not in table:
                continue
            v = np.asarray(table[k], float)
            good = v[ok & np.isfinite(v)]
            if good.size == 0:
                rows.append([k, u, "–", "–", "–", "0"])
                continue
            rows.append([k, u, fmt(good.min()), fmt(np.median(good)), fmt(good.max()),
                         str(good.size)])  # fmt: skip
        rep.add(Table(["KPI", "unit", "min", "median", "max", "OK points"], rows,
                      "over the points whose status is OK"))  # fmt: skip
    _sensitivities(d, rep)
    rep.add(Heading(2, "Figures"))
    embed_pngs(d, rep, sorted((d / "figures").glob("*.png")) if (d / "figures").is_dir()
                else [])  # fmt: skip


def _sensitivities(d: Path, rep: Report) -> None:
    sens = load_json(d / "sensitivities.json")
    if isinstance(sens, dict) and sens.get("ranked"):
        rep.add(Heading(2, "Sensitivities"))
        rows = sens["ranked"]
        keys = list(rows[0])
        rep.add(Table(keys, [[fmt(r[k]) if not isinstance(r[k], str) else r[k] for k in keys]
                             for r in rows],
                      f"mode {sens.get('mode')}; elasticity e = (dK/K)/(dp/p) (bars of e, "
                      "not a one-at-a-time tornado)"))  # fmt: skip


def sensitivity_report(d: Path, rep: Report) -> None:
    """A `tvsjax sensitivity` directory: sensitivities.json (+ csv) and tornado figures."""
    sens = load_json(d / "sensitivities.json") or {}
    rep.add(Heading(2, "Provenance"))
    rows = [[k, fmt(v) if not isinstance(v, str) else v] for k, v in sens.items()
            if isinstance(v, (str, int, float))]  # fmt: skip
    st = sens.get("status") or {}
    flags = st.get("flags", "")  # sweep.status_flags: names joined by "|"
    flags = flags.split("|") if isinstance(flags, str) else list(flags)
    rows.append(["status", ", ".join(f for f in flags if f) or "–"])
    rows += [[f"point: {k}", fmt(v)] for k, v in (sens.get("point") or {}).items()]
    rows += [[f"KPI: {k}", fmt(v)] for k, v in (sens.get("kpi_values") or {}).items()]
    rep.add(Table(["item", "value"], rows))
    rep.add(Heading(2, "Statuses"))
    rep.add(status_legend_table())
    _sensitivities(d, rep)
    rep.add(Heading(2, "Figures"))
    embed_pngs(d, rep, sorted((d / "figures").glob("*.png")) if (d / "figures").is_dir()
                else [])  # fmt: skip
