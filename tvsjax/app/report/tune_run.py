"""The report of a `tvsjax tune` run directory (result.json, summary.json, checkpoint, PNGs)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax._errors import UserError
from tvsjax.app import figures as F
from tvsjax.app.report.document import (
    Heading,
    Image,
    Para,
    Report,
    Table,
    delta_cell,
    embed_pngs,
    flags_cell,
    fmt,
    pct,
    status_legend_table,
)
from tvsjax.app.report.reading import load_json


def tune_report(d: Path, rep: Report) -> None:
    from tvsjax import export

    result = load_json(d / "result.json")
    summary = load_json(d / "summary.json") or {}
    if not isinstance(result, dict) or result.get("finished") is not True:
        rep.add(Para("This tuning run has not finished (no result.json): resume it with "
                     f"'tvsjax tune JOB.toml --out {d} --resume'. What exists is shown.",
                     "verdict-fail"))  # fmt: skip
        ck = load_json(d / "checkpoint.json")
        if isinstance(ck, dict):
            rep.add(Table(["item", "value"], [[k, fmt(v) if not isinstance(v, str) else v]
                                              for k, v in ck.items()
                                              if isinstance(v, (str, int, float))]))  # fmt: skip
        embed_pngs(d, rep, sorted(d.glob("*.png")))
        return
    verdict = result.get("verdict", {})
    obj = result.get("objective", {})
    passed = verdict.get("passed") is True
    b, t = obj.get("baseline_heldout_exact"), obj.get("tuned_heldout_exact")
    alloc = "exact"
    if b is None or t is None:
        tables = summary.get("tables", {})
        b = tables.get("baseline/differentiable/heldout", {}).get("objective_mean")
        t = tables.get("tuned/differentiable/heldout", {}).get("objective_mean")
        alloc = "differentiable"
    rep.add(Heading(2, "Verdict"))
    change = pct(t, b) if b is not None and t is not None else "–"
    rep.add(Para(
        f"{'PASSED' if passed else 'FAILED'}: the held-out objective (lower is better) under "
        f"the {alloc} allocator went from {fmt(b)} (PER baseline) to {fmt(t)} (tuned), "
        f"{change}. {'The tuned controller is better.' if passed else 'Not an improvement.'}",
        "verdict-pass" if passed else "verdict-fail",
    ))  # fmt: skip
    rep.add(Para(f"Next step: export it into the car's configuration with 'tvsjax export {d} "
                 "--format all' (MATLAB startup.m style, C header, JSON, TOML); compare with "
                 f"the team's file with 'tvsjax export {d} --diff startup.m'."))  # fmt: skip

    rep.add(Heading(2, "Provenance"))
    prov = result.get("provenance", {})
    rows = [[k, fmt(v) if not isinstance(v, str) else v] for k, v in prov.items()]
    for k in ("steps_run", "best_step", "nonfinite_gradients", "seconds", "first_step_seconds",
              "job_hash"):
        if summary.get(k) is not None:
            rows.append([k, fmt(summary[k]) if not isinstance(summary[k], str) else summary[k]])
    if "tuned_parameters" in summary:
        rows.append(["tuned parameters", ", ".join(summary["tuned_parameters"])])
    rep.add(Table(["item", "value"], rows))

    rep.add(Heading(2, "Objective, baseline vs tuned"))
    tables = summary.get("tables", {})
    rows = []
    for part in ("train", "heldout"):
        for al in ("differentiable", "exact"):
            tb = tables.get(f"baseline/{al}/{part}")
            tt = tables.get(f"tuned/{al}/{part}")
            if tb and tt:
                bo, to = tb["objective_mean"], tt["objective_mean"]
                rows.append([part, al, fmt(bo), fmt(to), delta_cell("yaw_rms", to, bo),
                             pct(to, bo)])  # fmt: skip
    rep.add(Table(["set", "allocator", "baseline", "tuned", "Δ", "Δ %"], rows,
                  "Mean objective (lower is better; green: tuned is better)"))  # fmt: skip
    gap = summary.get("allocator_gap")
    if gap:
        rep.add(
            Para(
                "Gap between the exact and the differentiable allocator on the held-out "
                "objective: " + ", ".join(f"{k} {fmt(v)}" for k, v in gap.items())
            )
        )

    from tvsjax.kpis import KPI_UNITS

    for part in ("heldout", "train"):
        for al in ("exact", "differentiable"):
            tb = tables.get(f"baseline/{al}/{part}")
            tt = tables.get(f"tuned/{al}/{part}")
            if not (tb and tt):
                continue
            rep.add(Heading(3, f"{'Held-out' if part == 'heldout' else 'Training'} scenarios, "
                               f"{al} allocator"))  # fmt: skip
            ks = [k for k in ("yaw_rms", "beta_peak", "ay_peak", "exit_speed", "energy",
                              "torque_chatter") if k in tb.get("kpis", {})]  # fmt: skip
            cols = ["scenario", "objective base", "objective tuned", "Δ %", "status tuned"]
            for k in ks:
                cols += [f"{k} base [{KPI_UNITS.get(k, '')}]", f"{k} tuned", f"Δ {k}"]
            rows = []
            from tvsjax.app.statuses import flag_names

            for i, n in enumerate(tb["names"]):
                ob, ot = tb["objective"][i], tt["objective"][i]
                row = [n, fmt(ob), fmt(ot), (pct(ot, ob), "better" if ot < ob else "worse"),
                       flags_cell(flag_names(tt["status"][i]))]  # fmt: skip
                for k in ks:
                    vb, vt = tb["kpis"][k][i], tt["kpis"][k][i]
                    row += [fmt(vb), fmt(vt), delta_cell(k, vt, vb)]
                rows.append(row)
            rep.add(Table(cols, rows))
            break  # one allocator per set: exact when validated

    rep.add(Heading(2, "Controller values changed by tuning"))
    try:
        cp1 = export.controller_from_result(result, "controller")
        cp0 = export.controller_from_result(result, "baseline_controller")
    except UserError as exc:
        rep.add(Para(f"controller tables unreadable: {exc}", "note"))
    else:
        rep.add(_changes_table(export.per_values(cp0), export.per_values(cp1)))
        rep.add(Image("spline_before_after.png",
                      F.png_bytes(F.spline_figure([("PER baseline", cp0), ("tuned", cp1)])),
                      "Friction-limited yaw-rate spline, baseline and tuned"))  # fmt: skip
    rep.add(Heading(2, "Figures of the run"))
    embed_pngs(d, rep, sorted(d.glob("*.png")))
    rep.add(Heading(2, "Statuses"))
    rep.add(status_legend_table())


def _changes_table(old: Mapping[str, Any], new: Mapping[str, Any]) -> Table:
    """PER-named values that differ: name, unit, description, old, new, relative change."""
    from tvsjax.export import PER_NAMES

    rows = []
    same = 0
    for e in PER_NAMES:
        a, b = old.get(e.name), new.get(e.name)
        if a == b:
            same += 1
            continue
        va, vb = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
        if va.shape == vb.shape:
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.where(va != 0, (vb - va) / np.abs(va), np.nan)
            k = int(np.nanargmax(np.abs(rel))) if np.any(np.isfinite(rel)) else 0
            ch = f"{100 * rel[k]:+.1f} %" if np.isfinite(rel[k]) else "–"
            if va.size > 1:
                ch += f" (largest, element {k})"
        else:
            ch = f"length {va.size} -> {vb.size}"
        rows.append([e.name, e.unit, e.description, _vec(a), _vec(b), ch])
    cap = f"{len(rows)} values changed, {same} unchanged (PER's startup.m names; tvsjax.export)"
    return Table(["name", "unit", "meaning", "baseline", "tuned", "change"], rows, cap)


def _vec(v) -> str:
    if isinstance(v, list):
        return "[" + " ".join(fmt(x) for x in v) + "]"
    return fmt(v)
