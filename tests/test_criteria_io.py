"""Logs in and reports out: channel names shared with `tvsjax simulate`'s CSV, clear errors for
bad logs, the `tvsjax criteria` command, the seed 001 manoeuvres and the stochastic driver."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_criteria import CAR, bicycle  # noqa: E402  (the linear single-track reference)

from tvsjax import manoeuvres as man
from tvsjax._errors import UserError
from tvsjax.app.simulate_run import timeseries_csv
from tvsjax.cli import main
from tvsjax.criteria import channels as ch
from tvsjax.criteria import human
from tvsjax.criteria.evaluate import evaluate as evaluate_log
from tvsjax.kpis import Trace
from tvsjax.manoeuvres import N_STEER


@pytest.fixture(scope="module")
def ramp():
    t = np.arange(0.0, 8.0, 0.01)
    return bicycle(t, np.clip(t - 1.0, 0.0, None) * 0.008, 15.0)


def _trace(log) -> Trace:
    """A `kpis.Trace` carrying the log's channels (others zero), as the simulator returns."""
    n = log.n
    z1, z4 = np.zeros(n), np.zeros((n, 4))
    vals = {}
    for f in dataclasses.fields(Trace):
        a = getattr(log, f.name, None) if f.name in ch.Log.__dataclass_fields__ else None
        if a is not None:
            vals[f.name] = np.asarray(a)
        elif f.name in ("torque", "lb", "ub", "fz", "fx", "fy", "alpha", "slip", "utilisation"):
            vals[f.name] = z4
        else:
            vals[f.name] = z1
    return Trace(**vals)


def _write_csv(path, cols: dict):
    names = list(cols)
    rows = np.column_stack([np.asarray(cols[k], float) for k in names])
    np.savetxt(path, rows, delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def test_simulate_csv_is_a_log(ramp, tmp_path):
    p = tmp_path / "run.csv"
    p.write_text(timeseries_csv(_trace(ramp)))
    log = ch.load_csv(p)
    for name in ("t", "vx", "vy", "r", "ay", "delta", "steer_wheel"):
        np.testing.assert_allclose(
            np.asarray(getattr(log, name)), np.asarray(getattr(ramp, name)), rtol=1e-6, atol=1e-6
        )
    np.testing.assert_allclose(np.asarray(log.fy), np.asarray(ramp.fy), rtol=1e-6, atol=1e-3)


def _cols(log, drop=()):
    out = {}
    for name in ("t", "steer_wheel", "vx", "vy", "r", "ax", "ay", "delta"):
        if name not in drop and getattr(log, name) is not None:
            out[name] = np.asarray(getattr(log, name))
    return out


def test_bad_logs_name_the_channel_or_criterion(ramp, tmp_path):
    cols = _cols(ramp)
    with pytest.raises(UserError, match="'r'"):
        evaluate_log(ch.from_columns(_cols(ramp, drop=("r",))), "step_steer", CAR)
    t = cols["t"].copy()
    t[100] = t[99]
    with pytest.raises(UserError, match=r"'t' is not strictly increasing at index 100"):
        ch.from_columns({**cols, "t": t})
    ay = cols["ay"].copy()
    ay[250] = np.nan
    with pytest.raises(UserError, match=r"channel 'ay' has a NaN/Inf sample at index 250"):
        ch.from_columns({**cols, "ay": ay})
    with pytest.raises(UserError, match="fy_rr"):
        ch.from_columns({**cols, "fy_fl": cols["t"], "fy_fr": cols["t"], "fy_rl": cols["t"]})
    short = ch.from_columns({k: v[:150] for k, v in cols.items()})  # 1.5 s, steer at 1.0 s
    with pytest.raises(UserError, match="criterion 'step_response': log too short"):
        evaluate_log(short, "step_steer", CAR)
    p = tmp_path / "bad.csv"
    p.write_text("t,r\n0,1\n0.1,abc\n")
    with pytest.raises(UserError, match=r"line 3, channel 'r': 'abc' is not a number"):
        ch.load_csv(p)


def test_cli_on_csv_log_writes_table_and_figures(ramp, tmp_path):
    p = tmp_path / "ramp.csv"
    _write_csv(p, _cols(ramp))
    out = tmp_path / "out"
    assert main(["criteria", str(p), "--kind", "ramp_steer", "--out", str(out)]) == 0
    doc = json.loads((out / "criteria.json").read_text())
    ref = evaluate_log(ch.load_csv(p), "ramp_steer")
    got = doc["runs"][0]["criteria"]["understeer_gradient"]["K"]
    assert got["unit"] == "rad/(m/s^2)"
    np.testing.assert_allclose(got["value"], ref["understeer_gradient"]["K"], rtol=1e-6)
    csv_text = (out / "criteria.csv").read_text().splitlines()
    assert csv_text[0] == "run,kind,criterion,key,value,unit"
    assert any(",cornering_stiffness,C_front," in line for line in csv_text)
    figs = sorted(x.name for x in (out / "figures" / "ramp").iterdir())
    assert figs == ["slip_curve.png", "understeer.png"]


def test_cli_bad_log_writes_nothing(ramp, tmp_path, capsys):
    cols = _cols(ramp, drop=("vy",))  # lateral criteria need v_y (or --estimate)
    p = tmp_path / "novy.csv"
    _write_csv(p, cols)
    out = tmp_path / "out"
    assert main(["criteria", str(p), "--kind", "ramp_steer", "--out", str(out)]) == 2
    assert "needs channel(s) ['vy']" in capsys.readouterr().err
    assert not out.exists()
    assert [x.name for x in tmp_path.iterdir()] == ["novy.csv"]


def test_cli_on_run_directory(ramp, tmp_path):
    # a run directory as `tvsjax simulate` writes it: summary.json + timeseries/<name>.csv
    rd = tmp_path / "sim"
    (rd / "timeseries").mkdir(parents=True)
    step = bicycle(
        np.arange(0.0, 4.0, 0.01), np.where(np.arange(0.0, 4.0, 0.01) >= 1.0, 0.05, 0.0), 15.0
    )
    (rd / "timeseries" / "ramp.csv").write_text(timeseries_csv(_trace(ramp)))
    (rd / "timeseries" / "step.csv").write_text(timeseries_csv(_trace(step)))
    runs = [
        {"name": "ramp", "kind": "ramp_steer", "args": {"speed": 15.0}},
        {"name": "step", "kind": "step_steer", "args": {"speed": 15.0, "t_step": 1.0}},
        {"name": "accel", "kind": "acceleration", "args": {}},  # no criteria: skipped
    ]
    (rd / "summary.json").write_text(json.dumps({"runs": runs}))
    (rd / "timeseries" / "accel.csv").write_text(timeseries_csv(_trace(step)))
    out = tmp_path / "crit"
    assert main(["criteria", str(rd), "--out", str(out)]) == 0
    doc = json.loads((out / "criteria.json").read_text())
    assert [r["name"] for r in doc["runs"]] == ["ramp", "step"]
    sr = doc["runs"][1]["criteria"]["step_response"]
    assert sr["t_event"]["value"] == pytest.approx(1.0)  # from the builder's t_event
    assert (out / "figures" / "step" / "yaw_response.png").is_file()
    # again without --force: refused, the first result kept
    assert main(["criteria", str(rd), "--out", str(out)]) == 2
    assert (out / "criteria.json").is_file()


def test_seed001_manoeuvres_build_and_batch():
    ms = [
        man.sine_step(15.0, steer_deg=90.0, rate_deg_s=180.0, t_start=1.0),
        man.split_mu_braking_no_steerback(20.0, mu_low=0.4),
        man.fishhook(15.0, steer_deg=60.0, rate_deg_s=720.0, dwell=0.25),
        man.constant_radius(30.0, v_start=5.0, v_end=12.0, duration=30.0),
        man.step_steer(15.0),
    ]
    b = man.stack(ms)
    assert b.steer_t.shape == (5, N_STEER)
    s = ms[0]
    # half-cosine rise over T = 90/180 = 0.5 s: half way at 0.25 s, full at 0.5 s
    np.testing.assert_allclose(float(man.steer_at(s, 1.25)), math.radians(45.0), rtol=1e-3)
    np.testing.assert_allclose(float(man.steer_at(s, 3.0)), math.radians(90.0), rtol=1e-6)
    f = ms[2]
    t1 = 60.0 / 720.0
    np.testing.assert_allclose(float(man.steer_at(f, 1.0 + t1 + 0.25 + t1)), 0.0, atol=1e-6)
    np.testing.assert_allclose(
        float(man.steer_at(f, 1.0 + 3 * t1 + 0.25 + 1.0)), -math.radians(60.0), rtol=1e-6
    )
    nb = ms[1]
    assert float(nb.path_w) == 0.0 and float(jnp.max(jnp.abs(nb.steer_v))) == 0.0
    np.testing.assert_allclose(np.asarray(nb.mu_road), [0.4, 1.0, 0.4, 1.0])
    cr = ms[3]
    r = np.hypot(np.asarray(cr.path_x[8:]), np.asarray(cr.path_y[8:]) - 30.0)
    np.testing.assert_allclose(r, 30.0, rtol=1e-6)
    np.testing.assert_allclose(float(man.target_speed_at(cr, 30.0)), 12.0)
    with pytest.raises(UserError, match="radius must be >= 30 m"):
        man.constant_radius(20.0)
    assert set(man.BUILDERS).issuperset(
        {"sine_step", "split_mu_braking_no_steerback", "fishhook", "constant_radius"}
    )


def test_human_and_robot_error_distributions():
    m = man.step_steer(15.0, steer_deg=40.0, t_step=1.0, step_time=0.15, duration=4.0)
    n = 400
    rep = jax.jit(lambda e, k: human.repeats(m, e, k, n))
    hum = rep(human.DriverErrors.human(), jax.random.key(0))
    rob = rep(human.DriverErrors.robot(), jax.random.key(1))
    held_at = jax.jit(jax.vmap(lambda q: man.steer_at(q, 3.5)))
    a = math.radians(40.0)
    # held amplitude (plus offset and wander) relative to the nominal: human σ ≈ 5 % amplitude,
    # 0.5° offset and 1° wander, i.e. sqrt((0.05·40)² + 0.5² + 1²) = 2.29° at 1σ
    held = np.asarray(held_at(hum))
    np.testing.assert_allclose(np.std(np.rad2deg(held)), math.hypot(2.0, 0.5, 1.0), rtol=0.15)
    np.testing.assert_allclose(np.mean(held), a, rtol=0.02)
    # timing: the 50 % crossing of the steer spreads with σ_T = 0.1 s (plus the rate error)
    tt = jnp.linspace(0.0, 4.0, 4001)
    t50 = np.asarray(
        jax.jit(jax.vmap(lambda q: tt[jnp.argmax(jnp.abs(man.steer_at(q, tt)) > a / 2)]))(hum)
    )
    assert 0.08 < np.std(t50) < 0.13
    held_r = np.asarray(held_at(rob))
    assert np.std(np.rad2deg(held_r)) < 0.15  # the robot: 0.2 % of 40° and 0.05°


@pytest.mark.slow
def test_programme_and_repeatability_experiments_smoke(tmp_path, capsys):
    import sys

    sys.path.insert(0, "experiments")
    import seed001_programme
    import seed001_repeatability

    assert seed001_programme.main(["--smoke", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "seed001_programme.json").read_text())
    assert doc["runs"]["ramp_steer"]["criteria"]["cornering_stiffness"]["C_front"] > 0
    assert seed001_repeatability.main(["--smoke", "--n", "2", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "seed001_repeatability.json").read_text())
    verdicts = {c["verdict"] for p in rep["procedures"].values() for c in p["criteria"].values()}
    assert verdicts <= {"both", "robot only", "human only", "neither"}


@pytest.mark.slow
def test_cli_estimate_fills_sideslip_and_forces_from_the_ukf(ramp, tmp_path):
    p = tmp_path / "novy.csv"
    _write_csv(p, _cols(ramp, drop=("vy",)))
    out = tmp_path / "out"
    args = ["criteria", str(p), "--kind", "ramp_steer", "--out", str(out), "--estimate"]
    assert main(args) == 0
    doc = json.loads((out / "criteria.json").read_text())
    assert "estimated by the UKF" in doc["runs"][0]["notes"][0]
    c = doc["runs"][0]["criteria"]["cornering_stiffness"]
    assert c["C_front"]["value"] is not None and np.isfinite(c["C_front"]["value"])
