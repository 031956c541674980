"""The report of a `tvsjax simulate` run directory (summary.json, timeseries/, figures/)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax.app import figures as F
from tvsjax.app.report.document import (
    Heading,
    Image,
    Para,
    Report,
    Table,
    delta_cell,
    flags_cell,
    fmt,
    pct,
    status_legend_table,
)
from tvsjax.app.report.reading import CsvTrace, load_json, reference_path
from tvsjax.app.statuses import ALLOC_LEGEND

OVERVIEW_KPIS = ("yaw_rms", "ay_steady", "exit_speed", "energy")
"""The KPIs of the overview table and figure: tracking, grip used, speed held, energy."""

STEADY_KINDS = ("constant_velocity_turn", "ramp_steer", "constant_steer_increasing_speed",
                "step_steer", "skidpad")  # fmt: skip
"""Kinds whose understeer plot (steer vs a_y) is drawn."""


def _kpi_value(block: Mapping[str, Any] | None, name: str):
    if not block:
        return None
    v = (block.get("kpis") or {}).get(name)
    if isinstance(v, Mapping):
        v = v.get("value")
    return None if v is None else float(v)


def _applies(kind: str, name: str, block) -> bool:
    from tvsjax import kpis

    vals = {k: _kpi_value(block, k) for k in ("reached_75m", "stopped")}
    return kpis.applies(name, kind, vals)


def _sim_value(run, block, name):
    """A KPI of one run for display: None when it does not apply to the manoeuvre."""
    if block is None or not _applies(run.get("kind", ""), name, block):
        return None
    return _kpi_value(block, name)


def _target_speed(run) -> float | None:
    for k in ("speed", "v_start"):
        if isinstance(run.get("args", {}).get(k), (int, float)):
            return float(run["args"][k])
    return None


def _controller_of(run_dir: Path):
    """The run's controller (first scenario of its config.toml), or PER22's; and a note."""
    from tvsjax.controller import ControllerParams

    try:
        import jax

        from tvsjax import config as _cfg

        job = _cfg.build_job(_cfg.load_config(run_dir / "config.toml"))
        cp = jax.tree.map(lambda a: a[0], job.scenarios.controller)
        return cp, "the controller of the run's first scenario (config.toml)"
    except Exception as exc:  # noqa: BLE001 - any failure falls back to the default car
        return ControllerParams.per22(), f"PER22's controller (config.toml not usable: {exc})"


def _overview_figure(runs: list[Mapping[str, Any]]):
    names = [r["name"] for r in runs]
    fig, axes = F.new_figure((11, 0.42 * len(names) + 1.8), 1, len(OVERVIEW_KPIS), sharey=True)
    from tvsjax.kpis import KPI_UNITS

    y = np.arange(len(names))
    for ax, k in zip(axes, OVERVIEW_KPIS, strict=True):
        tv = [_sim_value(r, r, k) for r in runs]
        base = [_sim_value(r, r.get("baseline"), k) for r in runs]
        w = 0.38
        ax.barh(y - w / 2, [np.nan if v is None else v for v in tv], w, label="TV")
        ax.barh(y + w / 2, [np.nan if v is None else v for v in base], w, label="no TV")
        ax.set_title(f"{k} [{KPI_UNITS.get(k, '')}]", fontsize=9)
        ax.grid(True, axis="x", alpha=0.3)
        ax.axvline(0, color="0.5", lw=0.6)
    axes[0].set_yticks(y, names, fontsize=8)
    axes[0].invert_yaxis()
    axes[0].legend(fontsize=7)
    fig.suptitle("TV vs no TV per scenario (missing bar: KPI does not apply)", fontsize=10)
    return fig


def _run_figures(name: str, kind: str, args, tv: CsvTrace, base: CsvTrace | None,
                 wheelbase: float) -> list[tuple[str, Callable[[], Any], str]]:  # fmt: skip
    runs = [("TV", tv, True)] + ([("no TV (equal)", base, False)] if base is not None else [])
    ref = reference_path(kind, args)
    out = [
        ("path", lambda: F.path_figure(runs, ref), "Path" + (" and reference path" if ref else "")),
        ("speed", lambda: F.speed_figure(runs), "Speed vs the driver's target speed"),
        ("yaw_rate", lambda: F.yaw_rate_figure(runs), "Yaw rate (TV: with r_ref and r_des)"),
        ("gg", lambda: F.gg_figure(runs), "g-g diagram"),
    ]
    if kind in STEADY_KINDS:
        out.append(("understeer", lambda: F.understeer_figure(runs, wheelbase),
                    "Understeer: road-wheel angle vs lateral acceleration"))  # fmt: skip
    out += [
        ("power", lambda: F.power_figure(runs), "Battery power and energy"),
        ("torques", lambda: F.torques_figure(tv), "TV motor torques with their bounds"),
        ("utilisation", lambda: F.utilisation_figure(tv), "TV tire utilisation"),
    ]
    return [(f"{name}_{n}.png", make, cap) for n, make, cap in out]


def simulate_report(d: Path, rep: Report, *, authority: bool, max_runs: int) -> None:
    from tvsjax.kpis import KPI_NAMES, KPI_UNITS

    s = load_json(d / "summary.json")
    runs = list(s.get("runs", []))
    units = {**KPI_UNITS, **(s.get("kpi_units") or {})}
    has_base = any("baseline" in r for r in runs)
    rep.add(Heading(2, "Provenance"))
    sim = s.get("simulation", {})
    prov = [
        ["tvsjax version", s.get("tvsjax_version")],
        ["JAX version / backend", f"{s.get('jax_version')} / {s.get('backend')}"],
        ["created", s.get("created")],
        ["command", s.get("command")],
        ["job", s.get("source")],
        ["resolved job", s.get("config")],
        ["allocations", ", ".join(s.get("allocations", []))],
        ["simulation", ", ".join(f"{k}={v}" for k, v in sim.items())],
        ["runs", s.get("n_runs", len(runs))],
    ]
    for alloc, t in (s.get("timing") or {}).items():
        if isinstance(t, Mapping):
            prov.append([f"time, {alloc}", f"{fmt(t.get('total_s'), 3)} s (first chunk "
                         f"{fmt(t.get('first_chunk_s'), 3)} s, includes compilation)"])  # fmt: skip
    rep.add(Table(["item", "value"], [[k, fmt(v) if not isinstance(v, str) else v]
                                      for k, v in prov]))  # fmt: skip

    rep.add(Heading(2, "Statuses"))
    counts: dict[str, dict[str, int]] = {"TV": {}}
    if has_base:
        counts["no TV"] = {}
    for r in runs:
        for label, block in (("TV", r), ("no TV", r.get("baseline"))):
            if block is None:
                continue
            for f in block.get("status", {}).get("flags", ["OK"]):
                counts[label][f] = counts[label].get(f, 0) + 1
    rep.add(status_legend_table(counts))

    rep.add(Heading(2, "Overview: did torque vectoring help?"))
    if not has_base:
        rep.add(Para("This run has no no-TV baseline (run 'tvsjax simulate --compare-baseline' "
                     "for TV vs no TV); the tables show the TV car alone.", "note"))  # fmt: skip
    cols = ["run", "target speed [m/s]", "status TV"] + (["status no TV"] if has_base else [])
    for k in OVERVIEW_KPIS:
        u = units.get(k, "")
        cols += [f"{k} [{u}] TV"] + (["no TV", "Δ %"] if has_base else [])
    rows = []
    for r in runs:
        kind = r.get("kind", "")
        row = [r["name"], fmt(_target_speed(r)), flags_cell(r.get("status", {}).get("flags", []))]
        if has_base:
            row.append(flags_cell((r.get("baseline") or {}).get("status", {}).get("flags", [])))
        for k in OVERVIEW_KPIS:
            tv = _sim_value(r, r, k)
            row.append(fmt(tv) if _applies(kind, k, r) else "n/a")
            if has_base:
                b = _sim_value(r, r.get("baseline"), k)
                row.append(fmt(b) if _applies(kind, k, r.get("baseline")) else "n/a")
                row.append(delta_cell(k, tv, b, percent=True))
        rows.append(row)
    cap = ("Δ % = (TV − no TV) / |no TV|; green: better, red: worse; n/a: the KPI does not "
           "apply to the manoeuvre (tvsjax.kpis.KPI_APPLIES)")  # fmt: skip
    rep.add(Table(cols, rows, cap))
    if has_base:
        for r in runs:
            rep.add(Para(_verdict_line(r, units)))
    if runs:
        rep.add(Image("overview.png", F.png_bytes(_overview_figure(runs)),
                      "Overview of the key KPIs, TV vs no TV"))  # fmt: skip

    cp, cp_note = _controller_of(d)
    wheelbase = float(np.asarray(cp.geometry.wheelbase))
    if authority:
        from tvsjax.app.authority import authority_figure, authority_map

        rep.add(Heading(2, "Yaw-moment authority of torque vectoring"))
        m = authority_map(cp)
        rep.add(Para(f"Computed batched from the allocator (tvsjax.app.authority) for "
                     f"{cp_note}: the exact range of yaw moment the torque distribution can "
                     "add at each steady state (V, a_y), coasting (pedal 0)."))  # fmt: skip
        rep.add(Image("authority.png", F.png_bytes(authority_figure(m)),
                      "Torque-vectoring yaw-moment authority over (V, a_y)"))  # fmt: skip

    rep.add(Heading(2, "Scenarios"))
    ts_dir = d / "timeseries"
    for i, r in enumerate(runs):
        name, kind = r["name"], r.get("kind", "")
        rep.add(Heading(3, f"{name} ({kind})"))
        args = ", ".join(f"{k}={v}" for k, v in (r.get("args") or {}).items())
        extra = ""
        if r.get("overrides"):
            extra = "; overrides " + json.dumps(r["overrides"])
        rep.add(Para(f"{kind}({args}), {fmt(r.get('duration'))} s, seed {r.get('seed')}{extra}"))
        base = r.get("baseline")
        cols = ["KPI", "unit", "TV"] + (["no TV", "Δ", "Δ %"] if base else [])
        rows = []
        for k in [*KPI_NAMES, *(x for x in (r.get("kpis") or {}) if x not in KPI_NAMES)]:
            if k not in (r.get("kpis") or {}):
                continue
            ok = _applies(kind, k, r)
            tv = _kpi_value(r, k)
            row = [k, units.get(k, ""), fmt(tv) if ok else "n/a"]
            if base:
                b = _kpi_value(base, k)
                okb = _applies(kind, k, base)
                row += [fmt(b) if okb else "n/a"]
                row += [delta_cell(k, tv, b) if ok and okb else "–",
                        pct(tv, b) if ok and okb else "–"]  # fmt: skip
            rows.append(row)
        st = [["TV", flags_cell(r.get("status", {}).get("flags", []))]]
        if base:
            st.append(["no TV", flags_cell(base.get("status", {}).get("flags", []))])
        rep.add(Table(["car", "status"], st))
        rep.add(Table(cols, rows, "KPIs (definitions: tvsjax.kpis)"))
        if i >= max_runs:
            rep.add(Para(f"Figures shown for the first {max_runs} runs only.", "note"))
            continue
        csv_tv = ts_dir / f"{name}.csv"
        if csv_tv.is_file():
            tv_tr = CsvTrace(csv_tv)
            csv_b = ts_dir / "baseline" / f"{name}.csv"
            b_tr = CsvTrace(csv_b) if csv_b.is_file() else None
            for fname, make, cap in _run_figures(name, kind, r.get("args") or {}, tv_tr, b_tr,
                                                 wheelbase):  # fmt: skip
                rep.add(Image(fname, F.png_bytes(make(), dpi=90), f"{name}: {cap}"))
        else:
            pngs = sorted((d / "figures" / name).glob("*.png"))
            if pngs:
                rep.add(Para("No time series in this run directory (--no-timeseries); the "
                             "figures it wrote are shown.", "note"))  # fmt: skip
                for p in pngs:
                    rep.add(Image(f"{name}_{p.name}", p.read_bytes(), f"{name}: {p.stem}"))
            else:
                rep.add(Para("No time series and no figures for this run.", "note"))
    rep.add(Heading(2, "Allocation step codes"))
    rep.add(
        Table(
            ["code", "meaning"],
            [[k, v] for k, v in ALLOC_LEGEND.items()],
            "alloc_status column of the time series (tvsjax.allocator.AllocStatus)",
        )
    )


def _verdict_line(r: Mapping[str, Any], units) -> str:
    """One sentence per scenario: what TV changed against no TV."""
    parts = []
    kind = r.get("kind", "")
    base = r.get("baseline")
    for k, what in (("yaw_rms", "yaw-rate error"), ("ay_steady", "steady lateral acc."),
                    ("exit_speed", "exit speed"), ("energy", "energy")):  # fmt: skip
        tv, b = _sim_value(r, r, k), _sim_value(r, base, k)
        if tv is None or b is None:
            continue
        parts.append(f"{what} {fmt(tv, 3)} vs {fmt(b, 3)} {units.get(k, '')} ({pct(tv, b)})")
    flags = [f for f in r.get("status", {}).get("flags", []) if f != "OK"]
    tail = f"; TV status {', '.join(flags)}" if flags else ""
    tgt = _target_speed(r)
    at = f" at {fmt(tgt, 3)} m/s target" if tgt is not None else ""
    return f"{r['name']} ({kind}{at}): TV vs no TV: " + "; ".join(parts) + tail + "."
