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
    assert v["motor_limit_torque"] == [-ex["t_max"], ex["t_max"]]
    assert v["motor_limit_power"] == [ex["p_max"]] * 4
    assert v["motor_efficiency"] == [ex["eta_m"]] * 4
    assert v["t"] == 0.015 and v["RE"] == ex["r_eff"] and v["J_z"] == ex["izz"]
    assert v["gr"] == ex["gear"] and v["T2F"] == ex["c_t2f"]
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


# --- a team's real startup.m (issue 13, item 5) ---------------------------------------------------

# Written for this test in the style of PER's startup.m: section comments, a block comment,
# `...` continuations, Simulink.Parameter objects in both forms (value in the constructor, and
# the block form with .Value and other properties), casts, arithmetic on earlier scalars, a
# column vector, and the other things a real script holds (clear, addpath, load, strings,
# structs, a matrix, variables that are not controller constants). The numbers are PER22's
# (TVS_SPEC 1 and 4), typed here by hand.
TEAM_STARTUP = """\
%% PER22 Torque Vectoring - startup script
% Run before simulating TV_Controller.slx or generating code
clear; clc;
addpath('lib'); addpath('models/tire')
load('tire_data/Hoosier_R25B_fit.mat')   % brings in raw TTC data, not used below
g = 9.81;            % gravity [1x1][m/s^2]
Ts = 0.001;          % plant sample time [1x1][s]
mass = 296;          % vehicle mass incl. driver [1x1][kg]
model_name = 'TV_Controller';
opts.solver = 'ode4';

%% Control
P = 30; % Proportional gain for PI controller [1x1][1/s]
I = 30; % Integral gain for PI controller [1x1][1/s^2]
T = 100; % Control signal feedback gain [1x1][1/s]
mu_factor = Simulink.Parameter(2/3); % calspan vs actual [1x1][unitless]

%% Constants
t = Simulink.Parameter(0.015); % Controller timing [1x1][s]
RE = Simulink.Parameter(0.2228169); % Effective tire radius [1x1][m]
s = Simulink.Parameter([0.647895 0.62102]); % Half track width [1x2][m]
l = Simulink.Parameter([0.7922471, 0.7828529]); % CoG to axle [1x2][m]
gr = Simulink.Parameter([6.63043 6.63043 ...
    7.95652 7.95652]); % Gear ratio [1x4][unitless]
motor_limit_torque = Simulink.Parameter([-25 25]); % min & max motor torque [1x2][Nm]
motor_limit_power = Simulink.Parameter(15000*[1 1 1 1]); % not a literal row: skipped
motor_efficiency = Simulink.Parameter([0.85 0.85 0.85 0.85]);
gearbox_efficiency = Simulink.Parameter([0.97 0.97 0.97 0.97]);
J_z = Simulink.Parameter;
J_z.Value = 75;
J_z.CoderInfo.StorageClass = 'ExportedGlobal';
J_z.DataType = 'single';
min_speed_regen = Simulink.Parameter(85); % [1x1][rad/s]
T2F = Simulink.Parameter(single([29 29 35 35])); % Motor torque to ground force [1x4][1/m]

%{
Old tuning, kept for reference:
P = 12;
%}

%% Tunable Parameters
tau = Simulink.Parameter(0); % motor time constant [1x1][s]
k_limit = Simulink.Parameter(3.461);
Ku = Simulink.Parameter(0.24/g); % Understeer gradient [1x1][s^2/m]
V_target = Simulink.Parameter([0 3 6 9 12 15 18 21 25 31]);
max_yaw_field = Simulink.Parameter([1.34 1.34 1.34 1.66 1.14 1.24 0.754 0.849 0.85 0.85]);

%% Braking
brakecoeff = Simulink.Parameter([61.3278 61.3278 40.5366 40.5366]); % [1x4][Nm/MPa]

%% Steering Model
steer_slope = Simulink.Parameter(0.00962); S1 = Simulink.Parameter(7e-05);
S2 = Simulink.Parameter(-0.0038); S3 = Simulink.Parameter(0.6536);
S4 = Simulink.Parameter(0.1061);
steer_map = [0 1; 2 3];

%% Tire Models
A1 = Simulink.Parameter(39.8344); A2 = Simulink.Parameter(813.078);
B1 = 1.287e-06; B2 = -0.002325; B3 = 3.797;
C1 = -2.541e-09; C2 = 5.279e-06; C3 = -0.003943; C4 = 3.634;
FZ_C = Simulink.Parameter([0; 204.13; 427.04; 668.1; 895.72; 1124.4; 1324.4]);
C_param = Simulink.Parameter([0 13757.41 21278.97 26666.02 30253.47 30313.18 30313.18]);
a = 1.14; b = -0.03291; c = -1.14; d = -1.027; % R(k) = a*e^(b*k) + c*e^(d*k)
disp('startup done')
"""

TEAM_VALUES = {  # what the file says, in the file's own numbers
    "P": 30.0, "I": 30.0, "T": 100.0, "mu_factor": 2 / 3, "t": 0.015, "RE": 0.2228169,
    "s": [0.647895, 0.62102], "l": [0.7922471, 0.7828529],
    "gr": [6.63043, 6.63043, 7.95652, 7.95652], "motor_limit_torque": [-25.0, 25.0],
    "motor_efficiency": [0.85] * 4, "gearbox_efficiency": [0.97] * 4, "J_z": 75.0,
    "min_speed_regen": 85.0, "T2F": [29.0, 29.0, 35.0, 35.0], "tau": 0.0, "k_limit": 3.461,
    "Ku": 0.24 / 9.81, "V_target": [0.0, 3, 6, 9, 12, 15, 18, 21, 25, 31],
    "max_yaw_field": [1.34, 1.34, 1.34, 1.66, 1.14, 1.24, 0.754, 0.849, 0.85, 0.85],
    "brakecoeff": [61.3278, 61.3278, 40.5366, 40.5366], "steer_slope": 0.00962, "S1": 7e-05,
    "S2": -0.0038, "S3": 0.6536, "S4": 0.1061, "A1": 39.8344, "A2": 813.078, "B1": 1.287e-06,
    "B2": -0.002325, "B3": 3.797, "C1": -2.541e-09, "C2": 5.279e-06, "C3": -0.003943,
    "C4": 3.634, "FZ_C": [0.0, 204.13, 427.04, 668.1, 895.72, 1124.4, 1324.4],
    "C_param": [0.0, 13757.41, 21278.97, 26666.02, 30253.47, 30313.18, 30313.18],
    "a": 1.14, "b": -0.03291, "c": -1.14, "d": -1.027,
}  # fmt: skip


@pytest.fixture
def startup_m(tmp_path):
    p = tmp_path / "startup.m"
    p.write_text(TEAM_STARTUP)
    return p


def _line_of(text):
    return next(i for i, ln in enumerate(TEAM_STARTUP.splitlines(), 1) if text in ln)


def test_read_startup_reads_a_team_file_and_reports_what_it_skips(startup_m):
    team = export.read_startup(startup_m)  # a path
    assert team.known() == TEAM_VALUES
    assert team.source == str(startup_m)
    assert sorted(team.unknown) == ["Ts", "g", "mass"]
    assert team.lines["J_z"] == _line_of("J_z.Value = 75;")
    assert team.lines["gr"] == _line_of("gr = Simulink.Parameter([6.63043")
    skipped = {(ln, why.split(" (")[0]) for ln, _, why in team.ignored}
    for text, why in [
        ("clear; clc;", "not an assignment"),
        ("addpath('lib')", "not an assignment"),
        ("load('tire_data", "not an assignment"),
        ("model_name = ", "a string"),
        ("opts.solver", "a struct field"),
        ("J_z.CoderInfo", "Simulink.Parameter property CoderInfo.StorageClass"),
        ("J_z.DataType", "Simulink.Parameter property DataType"),
        ("motor_limit_power = ", "uses 'Simulink', which is not a scalar read before it"),
        ("steer_map = ", "a matrix"),
        ("disp('startup done')", "not an assignment"),
    ]:
        assert (_line_of(text), why) in skipped or any(
            ln == _line_of(text) for ln, _ in skipped
        ), (text, why, sorted(skipped))
    # the old tuning inside the %{ %} block comment is not read
    assert team.values["P"] == 30.0
    report = "\n".join(team.report())
    assert f"{startup_m}:{_line_of('steer_map')}: skipped" in report and "Ts" in report
    # the strict reader refuses the same file, naming the line
    with pytest.raises(UserError, match=f"line {_line_of('clear; clc;')}"):
        export.read_matlab(startup_m)
    assert export.read_matlab(startup_m, strict=False) == team.values


def test_read_startup_statement_forms():
    t = export.read_startup(
        "x = [1 -2, 3 * 4]; y = [1 - 2]; z = single(int32(7)); w = 2^3/4;\n"
        "v = Simulink.Parameter; v.Value = [1;2;3];\nu = x; q = undefined_thing + 1;\n"
    )
    # MATLAB's row rules: "1 -2" two elements, "1 - 2" one (closed form)
    assert t.values == {"x": [1.0, -2.0, 12.0], "y": [-1.0], "z": 7.0, "w": 2.0,
                        "v": [1.0, 2.0, 3.0], "u": [1.0, -2.0, 12.0]}  # fmt: skip
    assert [why for _, _, why in t.ignored] == [
        "uses 'undefined_thing', which is not a scalar read before it"
    ]


def test_startup_to_tuned_export_to_diff_round_trip(startup_m, run_dir, capsys):
    team = export.read_startup(startup_m)
    # the team's file as a controller: every value it has, PER22's for the tvsjax-only ones
    base = export.controller_from_per(team.values, ignore_unknown=True, partial=True,
                                      source=str(startup_m))  # fmt: skip
    assert export.missing_names(team.values) == ["motor_limit_power", *export.TVSJAX_ONLY]
    table = export.controller_table(base)
    assert table["p_gain"] == 30.0 and table["ku"] == 0.24 / 9.81 and table["period"] == 0.015
    assert table["tire.c_fz"] == TEAM_VALUES["FZ_C"]
    # the tuned export, read back, against the team's file: exactly the tuned names differ.
    # result.json as the float32 tuner writes it (tune.controller_dict: shortest float32
    # decimals), PER22 plus CHANGES
    from tvsjax import tune

    res = _result(controller={**tune.controller_dict(ControllerParams.per22()), **CHANGES})
    cp = export.controller_from_result(res)
    tuned = export.read_matlab(export.to_matlab(cp, _prov()))
    rows = {r.name: r for r in export.diff_values(team.values, tuned)}
    changed = sorted(n for n, r in rows.items() if r.status == "changed")
    # CHANGES in PER's names: p_gain P, i_gain I, yaw_rmax max_yaw_field, tire.kx_coef A1 A2,
    # tire.c_val C_param, mu_factor_y mu_factor, geometry.sf s (mu_factor_x and
    # tire.lambda_muy are tvsjax-only names, not in the team's file)
    assert changed == sorted(["P", "I", "max_yaw_field", "A1", "A2", "C_param", "mu_factor", "s"])
    assert rows["P"].old == 30.0 and rows["P"].new == 41.73
    assert rows["P"].rel == pytest.approx((41.73 - 30) / 30, rel=1e-12)
    assert rows["motor_limit_power"].status == "not in the old file"
    assert rows["tire_lambda_muy"].status == "not in the old file"
    assert {r.name for r in rows.values() if r.status == "only in the old file"} == {
        "Ts", "g", "mass"}  # fmt: skip
    assert rows["k_limit"].status == "unchanged"
    # K_u = 0.24/g in float32 is 0.024464831 (shortest float32 decimal): rounding, not a change
    assert rows["Ku"].status == "rounding only" and abs(rows["Ku"].rel) < 1e-7
    # the same through the CLI, writing nothing
    before = sorted(run_dir.rglob("*"))
    assert main(["export", str(run_dir), "--diff", str(startup_m)]) == 0
    cap = capsys.readouterr()
    out = cap.out.splitlines()
    p_line = next(ln for ln in out if ln.startswith("P "))
    assert "30" in p_line and "41.73" in p_line and "+39.1 %" in p_line
    assert "8 changed" in cap.out and "3 only in startup.m" in cap.out
    assert "\nKu " not in cap.out  # rounding only: counted, not listed
    assert "skipped 'steer_map = [0 1; 2 3]': a matrix" in cap.err
    assert sorted(run_dir.rglob("*")) == before


def test_export_refuses_to_overwrite_without_force(run_dir, capsys):
    assert main(["export", str(run_dir), "--format", "matlab"]) == 0
    f = run_dir / "export" / "startup_tvsjax.m"
    f.write_text("% edited by hand\n")
    _fails(["export", str(run_dir), "--format", "all"], capsys, "pass --force")
    assert f.read_text() == "% edited by hand\n"
    assert sorted(p.name for p in (run_dir / "export").iterdir()) == ["startup_tvsjax.m"]
    assert main(["export", str(run_dir), "--format", "all", "--force"]) == 0
    assert export.read_matlab(f)["P"] == 41.73
    # variant flags name the format they belong to
    _fails(["export", str(run_dir), "--format", "json", "--float"], capsys, "--format c or all")
    _fails(["export", str(run_dir), "--format", "c", "--plain"], capsys, "--format matlab or")
    _fails(["export", str(run_dir)], capsys, "give --format FORMAT")
    assert main(["export", str(run_dir), "--format", "c", "--float", "--force"]) == 0
    assert "static const float TVS_P = 41.73f;" in (run_dir / "export" / "tvs_params.h").read_text()


def test_plain_matlab_mode_round_trips_exactly(tmp_path):
    text = export.to_matlab(_cp(), _prov(), plain=True)
    assert "Simulink.Parameter(" not in text
    assert "k_limit = 3.4609999656677246; % Combined slip" in text
    p = tmp_path / "p.m"
    p.write_text(text)
    assert export.read_matlab(p) == export.per_values(_cp())


def test_mat_file_round_trips_exactly(run_dir):
    scipy_io = pytest.importorskip("scipy.io")
    assert main(["export", str(run_dir), "--format", "mat"]) == 0
    path = run_dir / "export" / "tvs_params.mat"
    assert export.read_mat(path) == export.per_values(_cp())
    raw = scipy_io.loadmat(str(path))
    assert raw["max_yaw_field"].shape == (1, 10) and raw["P"].shape == (1, 1)
    prov = json.loads(str(raw["tvsjax_provenance"][0]))
    assert prov["config_hash"] == PROVENANCE["config_hash"] and prov["verdict"]["passed"]


def test_float_c_header_values_and_length_macros():
    text = export.to_c_header(_cp(), _prov(), ctype="float")
    assert "#define TVS_max_yaw_field_LEN 10" in text
    assert "static const float TVS_max_yaw_field[TVS_max_yaw_field_LEN] = {1.5f, 1.34f," in text
    assert "static const float TVS_k_limit = 3.461f;" in text  # shortest float32 decimal
    got = export.read_c_header(text)  # the decimals as written; a C compiler rounds to float32
    for k, v in export.per_values(_cp()).items():
        np.testing.assert_array_equal(np.float32(got[k]), np.float32(v), err_msg=k)
    # the double header carries the same length macros, arrays keep their literal sizes
    dbl = export.to_c_header(_cp(), _prov())
    assert "#define TVS_V_target_LEN 10" in dbl and "TVS_V_target[10]" in dbl
    with pytest.raises(UserError, match="length macro TVS_n is not defined"):
        export.read_c_header("static const float TVS_x[TVS_n] = {1.0f};")


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_float_c_header_compiles_to_the_float32_values(tmp_path):
    values = export.per_values(_cp())
    (tmp_path / "tvs_params.h").write_text(export.to_c_header(_cp(), _prov(), ctype="float"))
    body = []
    for name, v in values.items():
        if isinstance(v, list):  # loop bound from the length macro
            body.append(f'for (i = 0; i < TVS_{name}_LEN; i++) printf("{name} %.9g\\n", '
                        f"(double)TVS_{name}[i]);")  # fmt: skip
        else:
            body.append(f'printf("{name} %.9g\\n", (double)TVS_{name});')
    src = ('#include <stdio.h>\n#include "tvs_params.h"\nint main(void) { int i; '
           + " ".join(body) + " return 0; }\n")  # fmt: skip
    (tmp_path / "t.c").write_text(src)
    subprocess.run(["cc", "-std=c99", "-Wall", "-Werror", "-o", str(tmp_path / "t"),
                    str(tmp_path / "t.c")], check=True, capture_output=True)  # fmt: skip
    out = subprocess.run([str(tmp_path / "t")], check=True, capture_output=True, text=True).stdout
    got: dict = {}
    for line in out.splitlines():
        k, x = line.split()
        got.setdefault(k, []).append(np.float32(float(x)))
    for name, v in values.items():
        assert got[name] == list(np.atleast_1d(np.float32(v))), name


def test_c_header_reader_accepts_a_path(tmp_path):
    p = tmp_path / "tvs_params.h"
    p.write_text(export.to_c_header(_cp(), _prov()))
    assert export.read_c_header(p) == export.per_values(_cp())
    with pytest.raises(UserError, match="no such C header"):
        export.read_c_header(tmp_path / "missing.h")



def test_static_settings_survive_result_and_export_round_trips():
    # A tuned `tvsjax` controller (loss-aware power row at free-rolling speeds) must come back
    # from result.json and from a JSON/TOML export with those settings, not PER22's defaults.
    import json as _json
    import tomllib as _tomllib

    from tvsjax.controller import ControllerParams
    from tvsjax.tuning.report import controller_dict, controller_static

    cp = ControllerParams.preset("tvsjax", yaw_form="friction")
    res = {"controller": controller_dict(cp), "controller_static": controller_static(cp)}
    back = export.controller_from_result(res)
    assert (back.power_row, back.power_speed, back.yaw_form) == ("loss_aware", "free_rolling",
                                                                 "friction")
    prov = {"package_version": "test"}
    for doc in (_json.loads(export.to_json(back, prov)),
                _tomllib.loads(export.to_toml(back, prov))):
        again = export.controller_from_export(doc)
        assert (again.power_row, again.power_speed, again.yaw_form) == (
            "loss_aware", "free_rolling", "friction")
    with pytest.raises(UserError, match="power_speed"):
        export.controller_from_result({**res, "controller_static": {"power_speed": "slip"}})
