"""`tvsjax report` (issue 13, items 2 and 4): the HTML page parsed back, the Markdown, the honest
statuses (OFF_PATH, SPEED_NOT_HELD, FALLBACK within the manoeuvre) recomputed here in NumPy,
and the tune and sweep reports.

The simulate run uses the shapes of tests/test_cli_simulate.py (chunks of 2 scenarios, 2 s,
float32), so in one pytest session the closed-loop programs compile once for both files.
"""

from __future__ import annotations

import base64
import csv
import html.parser
import json
import shutil

import numpy as np
import pytest

from tvsjax import export, kpis
from tvsjax._errors import UserError
from tvsjax.app import report
from tvsjax.app.statuses import STATUS_LEGEND
from tvsjax.cli import main
from tvsjax.controller import ControllerParams
from tvsjax.simulate import Status

PNG = b"\x89PNG\r\n\x1a\n"

JOB = """\
[simulation]
duration = 2.0

[[scenario]]
kind = "skidpad"
name = "skidpad"
speed = [11.0, 17.0]
laps = 0.3

[[scenario]]
kind = "braking"
name = "brake"
speed = 15.0
t_brake = 0.5
duration = 2.0

[[scenario]]
kind = "constant_velocity_turn"
name = "cvt"
speed = 21.0
steer_deg = 90.0
t_ramp = 0.2
ramp_time = 0.3
duration = 2.0
"""
NAMES = ["skidpad_speed11", "skidpad_speed17", "brake", "cvt"]


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    (d / "job.toml").write_text(JOB)
    out = d / "run"
    argv = ["simulate", str(d / "job.toml"), "--out", str(out), "--compare-baseline",
            "--chunk", "2", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert main(["report", str(out)]) == 0
    return out


class _Page(html.parser.HTMLParser):
    """Tables (header, rows of cell texts, the cells' classes), headings, images, URLs."""

    def __init__(self):
        super().__init__()
        self.tables: list[dict] = []
        self.headings: list[tuple[str, str]] = []
        self.images: list[str] = []
        self.urls: list[str] = []
        self._in = None  # "cell" or "heading" while collecting text
        self._text: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.urls += [a[k] for k in ("src", "href") if k in a]
        if tag == "table":
            self.tables.append({"head": [], "rows": [], "classes": []})
        elif tag == "tr":
            self._row, self._cls, self._th = [], [], False
        elif tag in ("td", "th"):
            self._in, self._text = "cell", []
            self._cls.append(a.get("class", ""))
            self._th |= tag == "th"
        elif tag in ("h1", "h2", "h3"):
            self._in, self._text, self._tag = "heading", [], tag
        elif tag == "img":
            self.images.append(a["src"])

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._row.append("".join(self._text).strip())
            self._in = None
        elif tag == "tr":
            t = self.tables[-1]
            if self._th:
                t["head"] = self._row
            else:
                t["rows"].append(self._row)
                t["classes"].append(self._cls)
        elif tag in ("h1", "h2", "h3"):
            self.headings.append((tag, "".join(self._text).strip()))
            self._in = None

    def handle_data(self, data):
        if self._in:
            self._text.append(data)

    def table(self, first_col: str) -> dict:
        return next(t for t in self.tables if t["head"] and t["head"][0] == first_col)

    def tables_with(self, first_col: str) -> list[dict]:
        return [t for t in self.tables if t["head"] and t["head"][0] == first_col]


@pytest.fixture(scope="module")
def page(sim_run):
    p = _Page()
    p.feed((sim_run / "report" / "report.html").read_text())
    return p


@pytest.fixture(scope="module")
def summary(sim_run):
    return json.loads((sim_run / "summary.json").read_text())


def test_report_files_and_self_contained_html(sim_run, page):
    files = {p.name for p in (sim_run / "report").iterdir()}
    assert files == {"report.html", "report.md", "report.json", "figures"}
    manifest = json.loads((sim_run / "manifest.json").read_text())
    assert report.detect(sim_run) == manifest["kind"] == "simulate"
    # self-contained: no reference to anything outside the page
    assert all(u.startswith("data:image/png;base64,") or u.startswith("#") for u in page.urls)
    for src in page.images:
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG
    # overview, authority, and per run: path, speed, yaw rate, g-g, (understeer for the
    # skidpads and the turn), power, torques, utilisation
    assert len(page.images) == 2 + 3 * 8 + 7
    h2 = [t for h, t in page.headings if h == "h2"]
    assert h2 == ["Provenance", "Statuses", "Overview: did torque vectoring help?",
                  "Yaw-moment authority of torque vectoring", "Scenarios",
                  "Allocation step codes", "Run directory manifest"]  # fmt: skip
    h3 = [t for h, t in page.headings if h == "h3"]
    assert h3 == [
        f"{n} ({k})"
        for n, k in zip(
            NAMES, ["skidpad", "skidpad", "braking", "constant_velocity_turn"], strict=True
        )
    ]


def test_status_legend_lists_every_flag_with_counts(page, summary):
    legend = page.table("flag")
    assert [r[0] for r in legend["rows"]] == ["OK", *(f.name for f in Status if f.value)]
    assert set(STATUS_LEGEND) == {r[0] for r in legend["rows"]}
    assert legend["head"] == ["flag", "meaning", "TV", "no TV"]
    for row in legend["rows"]:
        n_tv = sum(row[0] in r["status"]["flags"] for r in summary["runs"])
        n_base = sum(row[0] in r["baseline"]["status"]["flags"] for r in summary["runs"])
        assert row[2:] == [str(n_tv), str(n_base)], row


def test_kpi_tables_match_summary_with_units_deltas_and_na(page, summary):
    tables = page.tables_with("KPI")
    assert len(tables) == len(NAMES)
    for t, run in zip(tables, summary["runs"], strict=True):
        assert t["head"] == ["KPI", "unit", "TV", "no TV", "Δ", "Δ %"]
        rows = {r[0]: r for r in t["rows"]}
        assert set(rows) == set(kpis.KPI_NAMES)
        for k, row in rows.items():
            assert row[1] == kpis.KPI_UNITS[k]
            tv = run["kpis"][k]["value"]
            b = run["baseline"]["kpis"][k]["value"]
            vals = {n: v["value"] for n, v in run["kpis"].items()}
            if not kpis.applies(k, run["kind"], vals):
                assert row[2] == "n/a", (run["name"], k)
                continue
            assert row[2] == report.fmt(tv) and row[3] == report.fmt(b)
            if abs(tv - b) > 1e-3 * max(abs(tv), abs(b)) and abs(tv - b) > 1e-9:
                assert row[4] == report.fmt(tv - b, 3), (k, row)
    # a braking run has a braking distance; a skidpad has none, nor a time to 75 m
    skid, brake = (dict((r[0], r) for r in tables[i]["rows"]) for i in (0, 2))
    assert skid["braking_distance"][2] == "n/a" and skid["time_to_75m"][2] == "n/a"
    assert skid["max_lateral_offset"][2] == "n/a" and skid["path_error"][2] != "n/a"
    assert brake["ay_steady"][2] == "n/a" and brake["speed_error"][2] == "n/a"


def test_overview_colours_deltas_by_direction(page, summary):
    t = page.table("run")
    assert [r[0] for r in t["rows"]] == NAMES
    col = t["head"].index("yaw_rms [rad/s] TV")
    for row, cls, run in zip(t["rows"], t["classes"], summary["runs"], strict=True):
        tv, b = run["kpis"]["yaw_rms"]["value"], run["baseline"]["kpis"]["yaw_rms"]["value"]
        assert row[col] == report.fmt(tv)
        if abs(tv - b) > 1e-3 * max(tv, b):  # yaw-rate error: lower is better
            assert cls[col + 2] == ("better" if tv < b else "worse")
        assert row[t["head"].index("status TV")] == ", ".join(run["status"]["flags"])


def _csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return {h: np.asarray([float(r[j]) for r in rows[1:]]) for j, h in enumerate(rows[0])}


def _polyline_distance(x, y, px, py):
    ax, ay, bx, by = px[:-1], py[:-1], px[1:], py[1:]
    dx, dy = bx - ax, by - ay
    u = ((x[:, None] - ax) * dx + (y[:, None] - ay) * dy) / (dx * dx + dy * dy)
    u = np.clip(u, 0, 1)
    return np.min(np.hypot(x[:, None] - ax - u * dx, y[:, None] - ay - u * dy), axis=1)


def test_statuses_recomputed_from_the_time_series(sim_run, summary):
    """OFF_PATH, SPEED_NOT_HELD and FALLBACK from the CSV with NumPy (kpis.tracking's
    definitions re-implemented): the flags and KPIs of summary.json agree, and the fast
    skidpad (17 m/s on a 9.125 m radius needs 31.7 m/s² > the car's grip) leaves the path."""
    seen = set()
    for run in summary["runs"]:
        for block, sub in ((run, ""), (run["baseline"], "baseline/")):
            c = _csv(sim_run / "timeseries" / f"{sub}{run['name']}.csv")
            flags = set(block["status"]["flags"])
            seen |= flags
            k = {n: v["value"] for n, v in block["kpis"].items()}
            ref = report.reading.reference_path(run["kind"], run["args"])
            if ref is not None:
                err = np.max(_polyline_distance(c["x"], c["y"], *ref))
                assert k["path_error"] == pytest.approx(err, rel=1e-4, abs=1e-4)
            else:
                assert k["path_error"] == 0.0
            assert ("OFF_PATH" in flags) == (k["path_error"] > kpis.OFF_PATH_TOL)
            t = c["t"]
            v = np.hypot(c["vx"], c["vy"])
            w = (t >= run["duration"] - kpis.STEADY_WINDOW) & (t <= run["duration"] + 1e-9)
            if run["kind"] == "braking":  # pedal overridden from t_brake on
                w &= t < run["args"]["t_brake"]
            if w.any():
                se = np.mean(np.abs(v[w] - c["target_speed"][w]))
                tol = max(kpis.SPEED_TOL, kpis.SPEED_TOL_REL * np.mean(c["target_speed"][w]))
                assert k["speed_error"] == pytest.approx(se, rel=1e-3, abs=1e-4)
                assert ("SPEED_NOT_HELD" in flags) == (se > tol), (run["name"], se, tol)
            assert ("FALLBACK" in flags) == (k["fallback_fraction"] > 0)
            assert k["fallback_fraction"] == pytest.approx(np.mean(c["alloc_status"] != 0))
    assert "OFF_PATH" in seen


def test_reference_path_of_a_skidpad_is_the_circle():
    x, y = report.reading.reference_path("skidpad", {"speed": 11.0, "radius": 9.125})
    circle = x >= 0  # after the 5 m straight entry: centre (0, R) to the right (SAE y)
    np.testing.assert_allclose(np.hypot(x[circle], y[circle] - 9.125), 9.125, atol=1e-3)
    assert report.reading.reference_path("braking", {"speed": 15.0}) is None


def test_markdown_has_the_same_tables_and_its_figures(sim_run, page):
    md = (sim_run / "report" / "report.md").read_text()
    assert md.startswith("# tvsjax simulate report")
    figs = [ln.split("](", 1)[1].rstrip(")") for ln in md.splitlines() if ln.startswith("![")]
    assert len(figs) == len(page.images)
    for f in figs:
        assert (sim_run / "report" / f).read_bytes()[:8] == PNG
    assert "| flag | meaning | TV | no TV |" in md and "| SPEED_NOT_HELD |" in md
    js = json.loads((sim_run / "report" / "report.json").read_text())
    assert js["kind"] == "simulate" and len(js["tables"]) == len(page.tables)


def test_report_is_robust_to_missing_optional_files(sim_run, tmp_path, capsys):
    d = tmp_path / "run"
    shutil.copytree(sim_run, d, ignore=shutil.ignore_patterns("report"))
    shutil.rmtree(d / "timeseries")
    s = json.loads((d / "summary.json").read_text())
    for r in s["runs"]:
        del r["baseline"]
    (d / "summary.json").write_text(json.dumps(s))
    shutil.rmtree(d / "figures" / "brake")
    rep = report.build(d, authority=False)
    text = report.to_markdown(rep)
    assert "has no no-TV baseline" in text
    assert "No time series in this run directory" in text  # the PNGs it wrote are shown
    assert "No time series and no figures for this run." in text  # brake: neither
    # an existing report is kept unless --force; a non-run directory is refused
    assert main(["report", str(d), "--no-authority"]) == 0
    before = (d / "report" / "report.html").read_bytes()
    assert main(["report", str(d), "--no-authority"]) == 2
    assert "pass --force" in capsys.readouterr().err
    assert (d / "report" / "report.html").read_bytes() == before
    assert main(["report", str(d), "--no-authority", "--force"]) == 0
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "not a tvsjax run directory" in capsys.readouterr().err


# --- tune and sweep ------------------------------------------------------------------------------


def _tune_dir(tmp_path, finished=True):
    """A tuning run directory in the format `tvsjax.tune.run` writes (result.json with the
    controller tables of `tune.controller_dict`, summary.json tables of `tune._table`)."""
    from tvsjax import tune

    d = tmp_path / "tune"
    d.mkdir()
    base = tune.controller_dict(ControllerParams.per22())
    tuned = {**base, "p_gain": 41.73, "yaw_rmax": [1.5, *base["yaw_rmax"][1:]]}
    names = ["cvt_speed10", "step_steer"]

    def table(obj, st):
        return {"names": names, "objective": obj, "objective_mean": float(np.mean(obj)),
                "status": st, "kpis": {"yaw_rms": [0.2, 0.3], "energy": [1e4, 2e4]}}  # fmt: skip

    tables = {
        "baseline/differentiable/heldout": table([1.0, 2.0], [0, 0]),
        "tuned/differentiable/heldout": table([0.5, 1.5], [0, int(Status.SPEED_NOT_HELD)]),
        "baseline/exact/heldout": table([1.1, 2.1], [0, 0]),
        "tuned/exact/heldout": table([0.6, 1.4], [0, 0]),
    }
    summary = {"job_hash": "abc", "tuned_parameters": ["p_gain", "yaw_rmax"], "steps_run": 4,
               "best_step": 4, "nonfinite_gradients": 0, "seconds": 12.0,
               "tables": tables}  # fmt: skip
    (d / "summary.json").write_text(json.dumps(summary))
    (d / "checkpoint.json").write_text(json.dumps({"step": 4}))
    if finished:
        result = {"format": "tvsjax-tune-result", "version": 1, "finished": True,
                  "controller": tuned, "baseline_controller": base,
                  "provenance": {"package_version": "0.1.0", "git_commit": None,
                                 "config_hash": "abc", "date": "2026-01-01T00:00:00+00:00"},
                  "objective": {"train": 0.4, "heldout": 1.0, "baseline_heldout_exact": 1.6,
                                "tuned_heldout_exact": 1.0},
                  "verdict": {"passed": True, "message": "tuned controller improves"}}  # fmt: skip
        (d / "result.json").write_text(json.dumps(result))
    return d


def test_tune_report_verdict_changes_and_next_step(tmp_path):
    d = _tune_dir(tmp_path)
    assert report.detect(d) == "tune"
    rep = report.build(d)
    md = report.to_markdown(rep)
    # held-out objective 1.6 -> 1.0 under the exact allocator is -37.5 %: a fall, said as one
    assert "PASSED: the held-out objective (lower is better) under the exact allocator went " \
           "from 1.6 (PER baseline) to 1 (tuned), -37.5\u00a0%" in md  # fmt: skip
    assert f"tvsjax export {d} --format all" in md
    p = _Page()
    p.feed(report.to_html(rep))
    ch = {r[0]: r for r in p.table("name")["rows"]}
    assert set(ch) == {"P", "max_yaw_field"}
    assert ch["P"][1:5] == ["1/s", "Proportional gain for PI controller", "30", "41.73"]
    assert ch["P"][5] == f"{100 * (41.73 - 30) / 30:+.1f} %"
    scen = p.table("scenario")
    assert [r[0] for r in scen["rows"]] == ["cvt_speed10", "step_steer"]
    assert scen["rows"][0][3] == "-45.5\u00a0%"  # exact allocator: 1.1 -> 0.6
    assert len(p.images) == 1  # the spline before/after (the synthetic run has no PNGs)


def test_unfinished_tune_report_says_how_to_resume(tmp_path):
    d = _tune_dir(tmp_path, finished=False)
    md = report.to_markdown(report.build(d))
    assert "has not finished" in md and "--resume" in md


def test_sweep_report_statistics_over_ok_points(tmp_path):
    """A sweep directory as `tvsjax.sweep` writes it (summary.json with the parameters as
    `dataclasses.asdict(sweep.Parameter)`: name, lo, hi, unit, scale, points)."""
    d = tmp_path / "sweep"
    d.mkdir()
    summary = {"tvsjax_version": "0.1.0", "spec": "spec.toml", "spec_hash": "h", "design": "grid",
               "n_points": 4, "table": "results.csv", "kpis": {"yaw_rms": "rad/s"},
               "parameters": [{"name": "plant.mass", "lo": 270.0, "hi": 330.0, "unit": "kg",
                               "scale": "linear", "points": 4}],
               "status_counts": {"OK": 3, "SPUN_OUT": 1}}  # fmt: skip
    (d / "summary.json").write_text(json.dumps(summary))
    rows = [(0, 270.0, 0.10, 0), (1, 290.0, 0.30, 0), (2, 310.0, 0.20, 0), (3, 330.0, 9.0, 4)]
    text = "index,plant.mass,yaw_rms,status,status_flags\n" + "".join(
        f"{i},{m},{y},{s},{'OK' if s == 0 else 'SPUN_OUT'}\n" for i, m, y, s in rows
    )
    (d / "results.csv").write_text(text)
    rep = report.build(d)
    p = _Page()
    p.feed(report.to_html(rep))
    k = p.table("KPI")["rows"]
    assert k == [["yaw_rms", "rad/s", "0.1", "0.2", "0.3", "3"]]  # the SPUN_OUT point left out
    legend = {r[0]: r for r in p.table("flag")["rows"]}
    assert legend["SPUN_OUT"][2] == "1" and legend["OK"][2] == "3"
    assert p.table("name")["rows"][0][:4] == ["plant.mass", "270", "330", "kg"]


@pytest.mark.slow
def test_sweep_report_of_a_real_sweep(tmp_path):
    spec = tmp_path / "spec.toml"
    assert main(["sweep", "--example", "--out", str(spec)]) == 0
    text = spec.read_text().replace("n = 256", "n = 4").replace("chunk = 64", "chunk = 4")
    text = text.replace("duration = 5.0", "duration = 1.0").replace(
        'steer_deg = 45.0', 'steer_deg = 45.0\nduration = 1.0')  # fmt: skip
    spec.write_text(text)
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "--out", str(out), "--no-progress"]) == 0
    assert main(["report", str(out)]) == 0
    p = _Page()
    p.feed((out / "report" / "report.html").read_text())
    assert {r[0] for r in p.table("KPI")["rows"]} <= set(kpis.KPI_NAMES)
    assert len(p.images) >= 1


def test_unknown_directory_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no such run directory"):
        report.detect(tmp_path / "nope")
    assert export.PER_NAMES  # the tune report names values by export's table


def test_csv_trace_reads_units_in_headers_and_degrees(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("t [s],delta_deg (deg),torque_fl,torque_fr,torque_rl,torque_rr\n"
                 "0.015,90,1,2,3,4\n0.03,-45,5,6,7,8\n")  # fmt: skip
    tr = report.CsvTrace(p)
    np.testing.assert_array_equal(tr.t, [0.015, 0.03])
    np.testing.assert_allclose(tr.delta, [np.pi / 2, -np.pi / 4])
    np.testing.assert_array_equal(tr.torque, [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_sensitivity_report(tmp_path):
    """A `tvsjax sensitivity` directory as `sweep.write_sensitivities` writes it."""
    d = tmp_path / "sens"
    (d / "figures").mkdir(parents=True)
    doc = {"source": "s.toml", "spec_hash": "h", "at": "center", "mode": "jacfwd",
           "status": {"code": 48, "flags": "OFF_PATH|SPEED_NOT_HELD"}, "kpi_tol": 1e-9,
           "point": {"plant.mass": 300.0}, "kpi_values": {"yaw_rms": 0.1},
           "ranked": [{"kpi": "yaw_rms", "rank": 1, "parameter": "plant.mass",
                       "derivative": 1e-4, "elasticity": 0.3}]}  # fmt: skip
    (d / "sensitivities.json").write_text(json.dumps(doc))
    assert report.detect(d) == "sensitivity"
    p = _Page()
    p.feed(report.to_html(report.build(d)))
    assert p.table("kpi")["rows"] == [["yaw_rms", "1", "plant.mass", "0.0001", "0.3"]]
    assert ["point: plant.mass", "300"] in p.table("item")["rows"]
    assert ["status", "OFF_PATH, SPEED_NOT_HELD"] in p.table("item")["rows"]
