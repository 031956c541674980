"""The corpus of bad inputs (issue 12): each gives exit status 2, a message naming the file, key or
flag and the fix, no traceback, and leaves the output untouched. Every case fails before
anything is compiled, so the whole file runs in seconds."""

from __future__ import annotations

import os

import pytest

from tvsjax.cli import main

GARBAGE = bytes(range(256)) * 4  # not UTF-8 text
STEP = '[[scenario]]\nkind = "step_steer"\nspeed = 10.0\nduration = 2.0\n'


def _write(path, data):
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data)
    return path


def _job(tmp_path, text, name="job.toml"):
    return str(_write(tmp_path / name, text))


# (id, files to write {name: content}, argv with {tmp} for the directory, needles)
CASES = [
    ("config-check-binary", {"g.toml": GARBAGE}, ["config", "check", "{tmp}/g.toml"],
     ["g.toml", "not a TOML file (not UTF-8 text"]),
    ("simulate-binary", {"g.toml": GARBAGE}, ["simulate", "{tmp}/g.toml", "--out", "{tmp}/o"],
     ["g.toml", "not a TOML file"]),
    ("sweep-binary", {"g.toml": GARBAGE}, ["sweep", "{tmp}/g.toml", "--out", "{tmp}/o"],
     ["g.toml", "not a TOML file"]),
    ("tire-plot-binary", {"g.json": GARBAGE}, ["tire", "plot", "{tmp}/g.json", "--out", "{tmp}/o"],
     ["g.json", "not a tire parameter file"]),
    ("job-is-a-directory", {}, ["config", "check", "{tmp}"], ["is a directory"]),
    ("mass-in-grams", {"j.toml": "[car]\nmass = 296000\n" + STEP},
     ["simulate", "{tmp}/j.toml", "--out", "{tmp}/o"],
     ["car.mass = 296000.0 kg is outside the plausible range", '[ranges] "car.mass"']),
    ("no-friction", {"j.toml": "[car]\nmu_road = 0\n" + STEP},
     ["simulate", "{tmp}/j.toml", "--out", "{tmp}/o"], ["car.mu_road", "allowed range (0, inf)"]),
    ("steer-1e6", {"j.toml": STEP + "steer_deg = 1e6\n"},
     ["simulate", "{tmp}/j.toml", "--out", "{tmp}/o"],
     ["scenario[0].steer_deg = 1e+06 is outside the allowed range [-180, 180]"]),
    ("one-step-run", {"j.toml": STEP.replace("duration = 2.0", "duration = 0.001")},
     ["simulate", "{tmp}/j.toml", "--out", "{tmp}/o"], ["scenario[0].duration", "shorter than"]),
    ("default-event-after-end", {"j.toml": STEP.replace("duration = 2.0", "duration = 0.5")},
     ["simulate", "{tmp}/j.toml", "--out", "{tmp}/o"],
     ["scenario[0].t_step = 1 s (its default) is not before the manoeuvre's end (0.5 s)"]),
    ("bad-range-table", {"j.toml": "[ranges]\n'car.mass' = [9, 1]\n" + STEP},
     ["config", "check", "{tmp}/j.toml"], ["ranges.car.mass = [9, 1]: LO must be below HI"]),
    ("out-under-a-file", {"f": "a file"}, ["simulate", "--manoeuvre", "skidpad", "--out",
                                          "{tmp}/f/run"], ["--out", "cannot create its parent"]),
    ("sweep-example-with-spec", {"s.toml": "x = 1\n"}, ["sweep", "{tmp}/s.toml", "--example"],
     ["--example", "takes no SPEC"]),
    ("sweep-resume-nothing", {"s.toml": None}, ["sweep", "{tmp}/s.toml", "--out", "{tmp}/none",
                                                "--resume"], ["nothing to resume"]),
    ("sweep-local-with-ray-flags", {"s.toml": None},
     ["sweep", "{tmp}/s.toml", "--out", "{tmp}/o", "--workers", "3"],
     ["--workers needs --backend ray"]),
    ("resume-and-force", {"s.toml": None},
     ["sweep", "{tmp}/s.toml", "--out", "{tmp}/o", "--resume", "--force"],
     ["--resume and --force exclude each other"]),
    ("tune-out-is-a-file", {"f": "a file"}, ["tune", "--out", "{tmp}/f"],
     ["--out", "exists and is not a directory"]),
    ("tune-x64-job", {"t.toml": None}, ["tune", "{tmp}/t.toml", "--out", "{tmp}/o"],
     ["simulation.x64 = true asks for float64"]),
    ("tune-resume-nothing", {}, ["tune", "--out", "{tmp}/none", "--resume"],
     ["nothing to resume"]),
]  # fmt: skip


@pytest.mark.parametrize(("files", "argv", "needles"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])  # fmt: skip
def test_bad_input_is_a_clear_error(files, argv, needles, tmp_path, capsys):
    example = None
    for name, data in files.items():
        if data is None and argv[0] == "tune":  # the default tune job asking for float64
            from tvsjax import tune

            text = tune.DEFAULT_TOML
            assert "[train.simulation]" in text or "[simulation]" in text
            _write(tmp_path / name, text.replace("[simulation]", "[simulation]\nx64 = true", 1))
            continue
        if data is None:  # a valid sweep spec: the example
            assert main(["sweep", "--example", "--out", str(tmp_path / name)]) == 0
            example = name
            continue
        _write(tmp_path / name, data)
    capsys.readouterr()
    before = sorted(os.listdir(tmp_path))
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"tvsjax {argv[0]}: error: "), err
    for n in needles:
        assert n in err, err
    assert "Traceback" not in err
    assert sorted(os.listdir(tmp_path)) == before  # nothing written, not even a temp dir
    if example:
        assert (tmp_path / example).read_text().startswith("#")


def test_flag_type_errors_are_argparse_errors(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "spec.toml", "--workers", "0"])
    assert exc.value.code == 2
    assert "expected an integer >= 1, got 0" in capsys.readouterr().err


def test_bad_cpu_device_count_is_a_clear_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("TVSJAX_CPU_DEVICES", "many")
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "TVSJAX_CPU_DEVICES must be a positive integer, got 'many'" in err
    assert "Traceback" not in err and not (tmp_path / "run").exists()
