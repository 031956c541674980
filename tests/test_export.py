"""Export of a tuned controller (issue 5, item 5; TVS_SPEC 9): round trips, names, errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import tomllib

import numpy as np
import pytest

from tvsjax import export
from tvsjax import params as P
from tvsjax._errors import UserError
from tvsjax.cli import main
from tvsjax.controller import ControllerParams

PROVENANCE = {
    "package_version": "0.1.0",
    "git_commit": "0123456789abcdef0123456789abcdef01234567",
    "config_hash": "cfg-5e1f0c2a",
    "date": "2025-01-02T03:04:05+00:00",
}

# A few values changed, some with 17 significant digits (not representable in float32).
CHANGES = {
    "p_gain": 41.73,
    "i_gain": 12.345678901234567,
    "yaw_rmax": [1.5, 1.34, 1.3, 1.8123456789012345, 1.1, 1.2, 0.8, 0.85, 0.9, 0.9],
    "tire.kx_coef": [40.123456789, 800.5],
    "tire.c_val": [0.0, 13000.25, 21000.5, 26000.75, 30000.0, 30100.0, 30100.0],
    "tire.lambda_muy": 0.9,
    "mu_factor_y": 0.61,
    "mu_factor_x": 0.95,
    "geometry.sf": 0.6479,
}


def _table(cp) -> dict:
    return {n: np.asarray(P.get(cp, n)).tolist() for n in P.leaf_names(cp)}


def _result(**kw) -> dict:
    base = _table(ControllerParams.per22())  # the float32 values a float32 tuner would store
    tuned = {**base, **CHANGES}
    doc = {
        "format": "tvsjax-tune-result",
        "version": 1,
        "finished": True,
        "controller": tuned,
        "baseline_controller": base,
        "provenance": dict(PROVENANCE),
        "objective": {
            "train": 0.4321,
            "heldout": 0.5432,
            "baseline_heldout_exact": 0.71,
            "tuned_heldout_exact": 0.55,
        },
        "verdict": {"passed": True, "message": "tuned beats baseline by 22.5 % (held-out)"},
    }
    doc.update(kw)
    return doc


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "result.json").write_text(json.dumps(_result()))
    return d


def _expected() -> dict:
    return {**_result()["controller"], "period": 0.015}


def _prov():
    return export.provenance_from_result(_result(), "somewhere")


def _cp():
    return export.controller_from_result(_result())


def test_controller_from_result_keeps_float64_values():
    cp = _cp()
    assert export.controller_table(cp) == _expected()
    assert P.get(cp, "yaw_rmax").dtype == np.float64


def test_names_map_to_the_right_fields():
    cp = _cp()
    v = export.per_values(cp)
    ex = _expected()
    assert v["P"] == ex["p_gain"] and v["I"] == ex["i_gain"] and v["T"] == ex["t_gain"]
    assert v["max_yaw_field"] == ex["yaw_rmax"]
    assert v["V_target"] == ex["yaw_v"]
    assert v["A1"] == ex["tire.kx_coef"][0] and v["A2"] == ex["tire.kx_coef"][1]
    assert [v[f"B{i}"] for i in (1, 2, 3)] == ex["tire.mux_coef"]
    assert [v[f"C{i}"] for i in (1, 2, 3, 4)] == ex["tire.muy_coef"]
    assert [v[k] for k in "abcd"] == ex["tire.r_coef"]
    assert [v[f"S{i}"] for i in (1, 2, 3, 4)] == ex["steering.coef"]
    assert v["FZ_C"] == ex["tire.c_fz"] and v["C_param"] == ex["tire.c_val"]
    assert v["mu_factor"] == ex["mu_factor_y"] and v["mu_factor_x"] == ex["mu_factor_x"]
    assert v["s"] == [ex["geometry.sf"], ex["geometry.sr"]]
    assert v["l"] == [ex["geometry.lf"], ex["geometry.lr"]]
    assert v["motor_limit_torque"] == [-ex["t_motor"], ex["t_motor"]]
    assert v["motor_limit_power"] == [ex["p_motor"]] * 4
    assert v["motor_efficiency"] == [ex["eta_m"]] * 4
    assert v["t"] == 0.015 and v["RE"] == ex["r_eff"] and v["J_z"] == ex["j_z"]
    assert v["gr"] == ex["gear_ratio"] and v["T2F"] == ex["c_t2f"]
    assert v["brakecoeff"] == ex["brake_coef"] and v["Ku"] == ex["ku"]
    assert v["k_limit"] == ex["k_limit"] and v["tau"] == ex["tau_motor"]
    assert v["min_speed_regen"] == ex["omega_regen_min"]
    assert v["steer_slope"] == ex["steering.slope"]


def test_every_controller_element_is_exported_exactly_once():
    """Perturb each element of each leaf: exactly one exported name changes (no field is
    dropped, none is written under two names)."""
    cp = export._float64_controller()
    ref = export.per_values(cp)
    for n in P.leaf_names(cp):
        for i in range(np.size(P.get(cp, n))):
            name = f"{n}[{i}]" if np.ndim(P.get(cp, n)) else n
            old = float(P.get(cp, name))
            v = export.per_values(export._set(cp, name, old + 0.125, source="t"))
            changed = [k for k in ref if v[k] != ref[k]]
            assert len(changed) == 1, (name, changed)


def test_matlab_round_trip_exact():
    base = export.controller_from_result(_result(), "baseline_controller")
    text = export.to_matlab(_cp(), _prov(), baseline=base)
    values = export.read_matlab(text)
    assert values == export.per_values(_cp())
    assert export.controller_table(export.controller_from_per(values)) == _expected()
    # PER's form: gains plain, the rest Simulink.Parameter, comments with [size][unit]
    lines = {ln.split("=")[0].strip(): ln for ln in text.splitlines() if " = " in ln}
    assert lines["P"].startswith("P = 41.73; % Proportional gain for PI controller [1x1][1/s]")
    assert lines["k_limit"].startswith(
        "k_limit = Simulink.Parameter(3.4609999656677246); % Combined slip"
    )
    assert "[1x10][rad/s]" in lines["max_yaw_field"]
    assert "Simulink.Parameter([0 3 6 9 12 15 18 21 25 31])" in lines["V_target"]
    assert "baseline" in lines["max_yaw_field"] and "baseline" not in lines["V_target"]


def test_c_header_round_trip_exact():
    text = export.to_c_header(_cp(), _prov())
    values = export.read_c_header(text)
    assert values == export.per_values(_cp())
    assert export.controller_table(export.controller_from_per(values)) == _expected()
    assert text.count("#ifndef TVS_PARAMS_H") == 1 and "#endif" in text
    assert "static const double TVS_max_yaw_field[10] = {" in text
    assert "static const double TVS_P = 41.73; /* Proportional gain" in text


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_header_compiles_to_the_same_doubles(tmp_path):
    values = export.per_values(_cp())
    (tmp_path / "tvs_params.h").write_text(export.to_c_header(_cp(), _prov()))
    body = []
    for name, v in values.items():
        n = len(v) if isinstance(v, list) else 0
        if n:
            body.append(f'for (i = 0; i < {n}; i++) printf("{name} %.17g\\n", TVS_{name}[i]);')
        else:
            body.append(f'printf("{name} %.17g\\n", TVS_{name});')
    src = (
        '#include <stdio.h>\n#include "tvs_params.h"\n#include "tvs_params.h"\n'
        "int main(void) { int i; " + " ".join(body) + " return 0; }\n"
    )
    (tmp_path / "t.c").write_text(src)
    subprocess.run(
        ["cc", "-std=c99", "-Wall", "-Werror", "-o", str(tmp_path / "t"), str(tmp_path / "t.c")],
        check=True,
        capture_output=True,
    )
    out = subprocess.run([str(tmp_path / "t")], check=True, capture_output=True, text=True).stdout
    got: dict = {}
    for line in out.splitlines():
        k, x = line.split()
        got.setdefault(k, []).append(float(x))
    for name, v in values.items():
        assert got[name] == (v if isinstance(v, list) else [v]), name


def test_json_and_toml_round_trip_exact():
    cp, base = _cp(), export.controller_from_result(_result(), "baseline_controller")
    for text, parse in (
        (export.to_json(cp, _prov(), baseline=base), json.loads),
        (export.to_toml(cp, _prov(), baseline=base), tomllib.loads),
    ):
        doc = parse(text)
        assert doc["format"] == "tvsjax-controller-export" and doc["version"] == 1
        assert export.controller_table(export.controller_from_export(doc)) == _expected()
        assert doc["parameters"] == export.per_values(cp)
        assert doc["meta"]["max_yaw_field"]["tvsjax"] == ["yaw_rmax"]
        assert doc["meta"]["max_yaw_field"]["unit"] == "rad/s"
        assert doc["baseline_controller"]["p_gain"] == 30.0
        prov = doc["provenance"]
        assert prov["config_hash"] == PROVENANCE["config_hash"]
        assert prov["git_commit"] == PROVENANCE["git_commit"]
        assert prov["objective"]["heldout"] == 0.5432 and prov["verdict"]["passed"] is True


def test_export_documents_disagreeing_tables_are_refused():
    doc = json.loads(export.to_json(_cp(), _prov()))
    doc["parameters"]["P"] = 1.0
    with pytest.raises(UserError, match="disagree"):
        export.controller_from_export(doc)


def test_readers_reject_what_they_do_not_read():
    with pytest.raises(UserError, match="line 2"):
        export.read_matlab("P = 3;\nx = single([1 2]);\n")
    with pytest.raises(UserError, match="twice"):
        export.read_matlab("P = 3;\nP = 4; % again\n")
    assert export.read_matlab("% c\n\nx = [1, 2.5e-3 -4];\ny=Simulink.Parameter(.5);") == {
        "x": [1.0, 0.0025, -4.0],
        "y": 0.5,
    }
    with pytest.raises(UserError, match="has 3 values"):
        export.read_c_header("static const double TVS_x[2] = {1.0, 2.0, 3.0};")
    bad = export.per_values(_cp())
    bad["motor_efficiency"] = [0.85, 0.85, 0.9, 0.85]
    with pytest.raises(UserError, match="one value for all motors"):
        export.controller_from_per(bad)


def test_cli_export_all_formats_with_provenance(run_dir, capsys):
    assert main(["export", str(run_dir), "--format", "all"]) == 0
    files = sorted(p.name for p in (run_dir / "export").iterdir())
    assert files == sorted(export.DEFAULT_FILENAMES.values())
    for name in files:
        text = (run_dir / "export" / name).read_text()
        for needle in (PROVENANCE["config_hash"], PROVENANCE["git_commit"], "0.5432", "22.5 %"):
            assert needle in text, (name, needle)
        assert "PASSED" in text or '"passed": true' in text or "passed = true" in text
    m = export.read_matlab((run_dir / "export" / "startup_tvsjax.m").read_text())
    assert export.controller_table(export.controller_from_per(m)) == _expected()
    assert "startup_tvsjax.m" in capsys.readouterr().out


def test_cli_export_one_format_to_a_file(run_dir, tmp_path):
    out = tmp_path / "elsewhere" / "params.h"
    assert main(["export", str(run_dir), "--format", "c", "--out", str(out)]) == 0
    assert export.read_c_header(out.read_text())["P"] == 41.73
    assert not (run_dir / "export").exists()


def _no_new_files(tmp_path, before):
    assert sorted(p for p in tmp_path.rglob("*")) == before


def _fails(argv, capsys, match):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err, err


def test_cli_errors_write_nothing(tmp_path, capsys):
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "checkpoint.json").write_text("{}")
    other = tmp_path / "other"
    other.mkdir()
    (other / "result.json").write_text(json.dumps(_result(format="tvsjax-simulate-summary")))
    newer = tmp_path / "newer"
    newer.mkdir()
    (newer / "result.json").write_text(json.dumps(_result(version=2)))
    notdone = tmp_path / "notdone"
    notdone.mkdir()
    (notdone / "result.json").write_text(json.dumps(_result(finished=False)))
    missing_key = tmp_path / "missing_key"
    missing_key.mkdir()
    r = _result()
    del r["controller"]["tire.r_coef"]
    (missing_key / "result.json").write_text(json.dumps(r))
    unknown_key = tmp_path / "unknown_key"
    unknown_key.mkdir()
    r = _result()
    r["controller"]["d_gain"] = 1.0
    (unknown_key / "result.json").write_text(json.dumps(r))
    bad_shape = tmp_path / "bad_shape"
    bad_shape.mkdir()
    r = _result()
    r["controller"]["steering.coef"] = [1.0, 2.0]
    (bad_shape / "result.json").write_text(json.dumps(r))
    failed = tmp_path / "failed"
    failed.mkdir()
    (failed / "result.json").write_text(
        json.dumps(_result(verdict={"passed": False, "message": "worse than PER"}))
    )
    before = sorted(p for p in tmp_path.rglob("*"))

    _fails(["export", str(tmp_path / "nope"), "--format", "all"], capsys, "no such run directory")
    _fails(["export", str(unfinished), "--format", "matlab"], capsys, "run not finished")
    _fails(["export", str(unfinished), "--format", "json"], capsys, f"--out {unfinished} --resume")
    _fails(["export", str(other), "--format", "all"], capsys, "not a tvsjax tuning result")
    _fails(["export", str(newer), "--format", "all"], capsys, "version 2")
    _fails(["export", str(notdone), "--format", "all"], capsys, "run not finished")
    _fails(["export", str(missing_key), "--format", "toml"], capsys, "tire.r_coef")
    _fails(["export", str(unknown_key), "--format", "toml"], capsys, "d_gain")
    _fails(["export", str(bad_shape), "--format", "c"], capsys, "steering.coef")
    _fails(["export", str(failed), "--format", "all", "--strict"], capsys, "worse than PER")
    with pytest.raises(SystemExit) as exc:
        main(["export", str(failed), "--format", "yaml"])
    assert exc.value.code == 2
    with pytest.raises(UserError, match="unknown export format"):
        export.export_run(failed, "yaml")
    _no_new_files(tmp_path, before)

    # without --strict a failed run is exported, loudly
    assert main(["export", str(failed), "--format", "matlab"]) == 0
    assert "verdict did not pass" in capsys.readouterr().err
    assert "FAILED: worse than PER" in (failed / "export" / "startup_tvsjax.m").read_text()


def test_refitted_spline_lengths_and_period_are_exported():
    r = _result()
    r["controller"]["tire.c_fz"] = [0.0, 300.0, 600.0, 900.0, 1200.0]
    r["controller"]["tire.c_val"] = [0.0, 15000.0, 24000.0, 29000.0, 30000.0]
    r["controller"]["period"] = 0.01
    cp = export.controller_from_result(r)
    values = export.read_matlab(export.to_matlab(cp, _prov()))
    assert values["FZ_C"] == r["controller"]["tire.c_fz"] and values["t"] == 0.01
    assert export.controller_from_per(values).period == 0.01
    r["controller"]["tire.c_val"] = [0.0, 1.0]
    with pytest.raises(UserError, match="same length"):
        export.controller_from_result(r)
