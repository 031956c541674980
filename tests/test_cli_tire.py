"""`tvsjax tire synth | fit | plot`: outputs, exit codes, messages, no partial output."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvsjax import tire
from tvsjax.cli import main

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    assert main(["tire", "synth", "--out", str(d), "--size", "small", "--seed", "2"]) == 0
    return d


def test_synth_writes_runs_and_truth(synth_dir):
    names = sorted(p.name for p in synth_dir.iterdir())
    assert names == [
        "manifest.json", "synth_cornering_SI.dat", "synth_drivebrake_SI.dat", "truth.json"
    ]
    doc = json.loads((synth_dir / "truth.json").read_text())
    assert doc["seed"] == 2 and doc["size"] == "small"


def test_fit_writes_params_report_tables_plots(synth_dir, tmp_path, capsys):
    out = tmp_path / "fit"
    files = sorted(str(p) for p in synth_dir.glob("*.dat"))
    rc = main(["tire", "fit", *files, "--out", str(out), "--steps", "30", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "binned" in text and "gradient" in text
    expect = {
        "manifest.json",
        "tire_params.json",
        "tire_params_binned.json",
        "per_tables.json",
        "fit_report.json",
        "force_slip_bins.png",
        "load_dependence.png",
        "resultant.png",
    }
    assert {p.name for p in out.iterdir()} == expect
    p = tire.load_params(out / "tire_params.json")
    fx, fy = tire.tire_forces(p, 700.0, 0.05, 0.0)
    assert 500 < float(fy) < 2000 and abs(float(fx)) < 1.0
    rep = json.loads((out / "fit_report.json").read_text())
    assert set(rep["errors"]) == {"binned", "gradient"}
    assert len(rep["errors"]["binned"]["per_bin"]) == 5
    tables = json.loads((out / "per_tables.json").read_text())
    assert {"A1", "C_param", "FZ_C", "a"} <= set(tables["binned"])
    binned = tire.load_params(out / "tire_params_binned.json")
    np.testing.assert_allclose(binned.kx_coef, [tables["binned"]["A1"], tables["binned"]["A2"]])
    for name in ("force_slip_bins.png", "load_dependence.png", "resultant.png"):
        assert (out / name).read_bytes()[:8] == PNG


def test_plot_default_and_file(tmp_path):
    assert main(["tire", "plot", "--out", str(tmp_path / "per22")]) == 0
    names = {p.name for p in (tmp_path / "per22").iterdir()}
    assert names == {"manifest.json", "tire_curves.png", "load_dependence.png", "resultant.png"}
    tire.save_params(tire.TireParams.per22(), tmp_path / "p.json")
    assert main(["tire", "plot", str(tmp_path / "p.json"), "--out", str(tmp_path / "f")]) == 0
    assert (tmp_path / "f" / "tire_curves.png").read_bytes()[:8] == PNG


def _fails(argv, capsys, *needles):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("tvsjax tire: error: ")
    for n in needles:
        assert n in err
    assert "Traceback" not in err


def test_bad_input_exit_2_and_no_output(synth_dir, tmp_path, capsys):
    out = tmp_path / "out"
    _fails(["tire", "fit", str(tmp_path / "missing.dat"), "--out", str(out)], capsys,
           "missing.dat", "file not found")  # fmt: skip
    bad = tmp_path / "trunc.dat"
    lines = (synth_dir / "synth_cornering_SI.dat").read_text().splitlines()[:50]
    lines[-1] = lines[-1].split("\t", 3)[0]
    bad.write_text("\n".join(lines) + "\n")
    good = str(synth_dir / "synth_drivebrake_SI.dat")
    _fails(["tire", "fit", good, str(bad), "--out", str(out)], capsys,
           "trunc.dat", "line 50", "truncated")  # fmt: skip
    (tmp_path / "p.json").write_text("{not json")
    _fails(["tire", "plot", str(tmp_path / "p.json"), "--out", str(out)], capsys, "p.json")
    _fails(["tire", "fit", good, "--out", str(out), "--steps", "-3"], capsys, "--steps")
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    _fails(["tire", "synth", "--out", str(afile)], capsys, "not a directory")
    assert afile.read_text() == "x"


def test_bad_flag_is_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tire", "fit", "x.dat", "--out", "o", "--load-bins", "200,abc"])
    assert exc.value.code == 2
    assert "expected loads in N" in capsys.readouterr().err
