"""`tvsjax simulate` and `tvsjax config`: the run directory, its JSON and CSV contents, exit
codes and messages, and that a failed command leaves nothing behind.

Compiling one closed-loop batch costs ~20 s here, so every simulation in this file (and the
smoke run of `experiments/per22_constant_velocity_turn.py`) uses the same shapes: chunks of 2
scenarios, 2 s, float32; the module fixture compiles the TV and the no-TV programs once.
"""

from __future__ import annotations

import csv
import json
import tomllib

import numpy as np
import pytest

from tvsjax import config as C
from tvsjax.cli import main
from tvsjax.kpis import KPI_NAMES, KPI_UNITS

PNG = b"\x89PNG\r\n\x1a\n"
FIGURES = {"path.png", "yaw_rate.png", "torques.png", "slips.png", "utilisation.png", "power.png"}

JOB = """\
[simulation]
duration = 2.0

[[scenario]]
kind = "constant_velocity_turn"
name = "cvt"
speed = [9.0, 15.0]
t_ramp = 0.5
ramp_time = 0.5
duration = 2.0

[[scenario]]
kind = "step_steer"
name = "left"
speed = 12.0
steer_deg = -40.0
t_step = 0.5
duration = 2.0
car.mass = 310.0
"""
NAMES = ["cvt_speed9", "cvt_speed15", "left"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    job = d / "job.toml"
    job.write_text(JOB)
    out = d / "run"
    argv = ["simulate", str(job), "--out", str(out), "--compare-baseline", "--chunk", "2",
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    return out


def test_run_directory_layout(run_dir):
    assert {p.name for p in run_dir.iterdir()} == {
        "manifest.json",
        "config.toml",
        "summary.json",
        "timeseries",
        "figures",
    }
    assert {p.name for p in (run_dir / "timeseries").glob("*.csv")} == {f"{n}.csv" for n in NAMES}
    assert {p.name for p in (run_dir / "timeseries" / "baseline").iterdir()} == {
        f"{n}.csv" for n in NAMES
    }
    for n in NAMES:
        figs = {p.name for p in (run_dir / "figures" / n).iterdir()}
        assert figs == FIGURES
        for f in figs:
            assert (run_dir / "figures" / n / f).read_bytes()[:8] == PNG
    # no temporary directories left next to it
    assert [p.name for p in run_dir.parent.iterdir() if p.name.startswith(".")] == []


def test_summary_contents(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["n_runs"] == 3 and s["allocations"] == ["differentiable", "equal"]
    assert s["tvsjax_version"] and s["jax_version"] and s["config"] == "config.toml"
    assert s["simulation"]["duration"] == 2.0 and s["simulation"]["x64_effective"] is False
    for alloc in ("differentiable", "equal"):
        t = s["timing"][alloc]
        assert t["chunk"] == 2 and t["n_chunks"] == 2 and t["total_s"] >= t["first_chunk_s"] > 0
    assert [r["name"] for r in s["runs"]] == NAMES
    assert s["figures"] == NAMES
    for r in s["runs"]:
        for block in (r, r["baseline"]):
            assert set(block["kpis"]) == set(KPI_NAMES)
            for k, v in block["kpis"].items():
                assert v["unit"] == KPI_UNITS[k] and np.isfinite(v["value"])
            assert block["status"]["flags"] == ["OK"] and block["status"]["code"] == 0
        assert r["allocation"] == "differentiable" and r["baseline"]["allocation"] == "equal"
    left = s["runs"][2]
    assert left["kind"] == "step_steer" and left["overrides"] == {"car": {"mass": 310.0}}
    assert left["args"]["steer_deg"] == -40.0 and left["seed"] == 2
    # the left step steer turns left (r < 0), both controllers; the right turns turn right
    assert left["kpis"]["ay_steady"]["value"] < -1.0
    assert left["baseline"]["kpis"]["ay_steady"]["value"] < -1.0
    for r in s["runs"][:2]:
        assert r["kpis"]["ay_steady"]["value"] > 0.5
    assert s["timeseries_units"]["torque"] == "N*m" and s["kpi_units"] == KPI_UNITS


def _csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.asarray(rows[1:], dtype=float)


def test_timeseries_match_the_summary(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    for i, name in enumerate(NAMES):
        head, data = _csv(run_dir / "timeseries" / f"{name}.csv")
        assert head[0] == "t" and "torque_fl" in head and "slip_rr" in head and "r_ref" in head
        assert "torque" not in head and len(head) == len(set(head))
        col = {h: data[:, j] for j, h in enumerate(head)}
        assert data.shape[0] == 133 and col["t"][-1] == pytest.approx(133 * 0.015)
        assert np.all(np.diff(col["t"]) > 0)
        # KPIs were computed from the same trace: ay_steady is the mean a_y of the last 2 s
        ay = s["runs"][i]["kpis"]["ay_steady"]["value"]
        assert np.mean(col["ay"]) == pytest.approx(ay, rel=1e-4, abs=1e-5)
        peak = s["runs"][i]["kpis"]["ay_peak"]["value"]
        assert np.max(np.abs(col["ay"])) == pytest.approx(peak, rel=1e-5)
        _, base = _csv(run_dir / "timeseries" / "baseline" / f"{name}.csv")
        assert base.shape == data.shape
        if name.startswith("cvt"):  # TV vectors: left and right torques differ in the turn
            assert np.max(np.abs(col["torque_fl"] - col["torque_fr"])) > 1.0


def test_resolved_config_reproduces_the_job(run_dir, tmp_path):
    text = (run_dir / "config.toml").read_text()
    assert text.startswith("# Resolved simulation job")
    job = tmp_path / "job.toml"
    job.write_text(JOB)
    assert C.load_config(run_dir / "config.toml") == C.load_config(job)
    doc = tomllib.loads(text)
    assert [t["name"] for t in doc["scenario"]] == NAMES


def test_existing_out_refused_then_forced(run_dir, tmp_path, capsys):
    job = tmp_path / "job.toml"
    job.write_text(JOB.replace('name = "left"', 'name = "left2"'))  # 3 runs, same shapes
    before = (run_dir / "summary.json").read_text()
    argv = ["simulate", str(job), "--out", str(run_dir), "--chunk", "2", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err and "Traceback" not in err
    assert (run_dir / "summary.json").read_text() == before
    out = tmp_path / "forced"
    (out / "old").mkdir(parents=True)
    argv = ["simulate", str(job), "--out", str(out), "--chunk", "2", "--no-progress",
            "--force", "--max-figures", "1", "--no-timeseries"]  # fmt: skip
    assert main(argv) == 0
    assert {p.name for p in out.iterdir()} == {
        "manifest.json", "config.toml", "summary.json", "figures"
    }
    assert {p.name for p in (out / "figures").iterdir()} == {"cvt_speed9"}
    s = json.loads((out / "summary.json").read_text())
    assert [r["name"] for r in s["runs"]] == ["cvt_speed9", "cvt_speed15", "left2"]
    assert "baseline" not in s["runs"][0] and s["timeseries"] is None


def test_quick_run_and_failure_leaves_nothing(tmp_path, monkeypatch, capsys):
    from tvsjax.app import figures as plots

    out = tmp_path / "quick"
    argv = ["simulate", "--manoeuvre", "constant_velocity_turn", "--arg", "speed=[9, 15]",
            "--arg", "t_ramp=0.5", "--arg", "duration=2", "--set", "controller.p_gain=20",
            "--out", str(out), "--no-progress", "--max-figures", "0"]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert [r["name"] for r in s["runs"]] == [
        "constant_velocity_turn_0_speed9",
        "constant_velocity_turn_0_speed15",
    ]
    assert C.load_config(out / "config.toml").controller == {"p_gain": 20.0}
    assert "constant_velocity_turn_0_speed15" in capsys.readouterr().out

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots, "all_figures", broken)
    out2 = tmp_path / "broken"
    with pytest.raises(RuntimeError, match="disk full"):
        main(argv[:-5] + ["--out", str(out2), "--no-progress"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quick"]


@pytest.mark.parametrize(
    "job,needles",
    [
        (JOB.replace("ramp_time", "ramp_tim"), ["scenario[0].ramp_tim: unknown key", "allowed:"]),
        (JOB.replace("car.mass = 310.0", "car.mass = -1"), ["scenario[1].car.mass", "-1.0"]),
        (JOB.replace('"step_steer"', '"step"'), ["scenario[1].kind = 'step'", "skidpad"]),
        (
            JOB.replace("duration = 2.0\n\n", "duration = 2.0\ndelay = 9\n\n", 1),
            ["simulation.delay = 9 is outside"],
        ),  # fmt: skip
        (JOB + "[bogus]\n", ["[bogus]: unknown section"]),
        (JOB.replace("speed = 12.0", "speed = 12.0 m/s"), ["job.toml: not valid TOML", "line"]),
        (JOB.replace('name = "left"', 'name = "cvt_speed9"'), ["scenario[1].name", "unique"]),
    ],
)
def test_bad_config_exit_2_names_the_key(job, needles, tmp_path, capsys):
    path = tmp_path / "job.toml"
    path.write_text(job)
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tvsjax simulate: error: ") and "Traceback" not in err
    for n in needles:
        assert n in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.toml"]


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--chunk", "0"], "--chunk must be >= 1"),
        (["--speed", "3"], "--speed and --arg need --manoeuvre"),
        (["--set", "car.mass"], "expected KEY=VALUE"),
        (["--set", "cars.mass=3"], "unknown section 'cars'"),
        (["--set", "simulation.allocation=equal", "--compare-baseline"], "already 'equal'"),
        (["--manoeuvre", "skidpad", "--arg", "laps=-1"], "scenario[0].laps = -1 is outside"),
        (["--set", "scenario.speed=50"], "scenario[0].speed = 50 is outside"),
    ],
)
def test_bad_options_exit_2(extra, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["simulate", "--out", str(out), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["simulate", "--out", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err and f.read_text() == "x"


def test_config_show_and_check(tmp_path, capsys):
    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    assert text == C.DEFAULT_TOML
    assert C.parse_config(tomllib.loads(text)) == C.default_config()
    path = tmp_path / "job.toml"
    assert main(["config", "show", "--out", str(path)]) == 0
    assert path.read_text() == C.DEFAULT_TOML
    capsys.readouterr()
    assert main(["config", "show", "--resolved"]) == 0
    resolved = capsys.readouterr().out
    assert C.parse_config(tomllib.loads(resolved)) == C.default_config()
    assert main(["config", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "valid; 7 run(s), 20 s" in out and "cvt_speed21: constant_velocity_turn(" in out
    path.write_text(C.DEFAULT_TOML.replace("p_gain = 30.0", "p_gain = -30.0").replace(
        "# p_gain", "p_gain"))  # fmt: skip
    assert main(["config", "check", str(path)]) == 2
    assert "controller.p_gain = -30.0 1/s is outside" in capsys.readouterr().err
