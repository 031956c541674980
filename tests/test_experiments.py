"""Smoke runs of the experiment scripts (their small sizes), in-process.

`per22_constant_velocity_turn --smoke` simulates 2 speeds for 2 s, the same shapes as
`tests/test_cli_simulate.py`, so in one pytest run it reuses those compiled programs.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
PNG = b"\x89PNG\r\n\x1a\n"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_per22_constant_velocity_turn_smoke(tmp_path, capsys):
    mod = _load("per22_constant_velocity_turn")
    assert mod.main(["--smoke", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"summary.json", "yaw_rate.png", "steady.png", "config.toml"}
    for f in ("yaw_rate.png", "steady.png"):
        assert (tmp_path / f).read_bytes()[:8] == PNG
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["smoke"] is True and s["settings"]["speeds_m_s"] == [9.0, 15.0]
    assert s["settings"]["steady_window_s"] == 0.5
    assert [r["speed"] for r in s["results"]] == [9.0, 15.0]
    for r in s["results"]:
        for label in ("tv", "no_tv"):
            st = r[label]["steady"]
            assert all(np.isfinite(v) for v in st.values())
            assert st["yaw_rate"] > 0.05 and st["ay"] > 0.5  # a right turn
            assert r[label]["status"]["flags"] == ["OK"]
    assert (tmp_path / "config.toml").read_text().count("[[scenario]]") == 2


@pytest.mark.slow
def test_track_lap_smoke(tmp_path, capsys):
    mod = _load("track_lap")
    assert mod.main(["--smoke", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert {r["variant"] for r in s["rows"]} == {"no_tv", "per22", "tvsjax"}
    for r in s["rows"]:  # a quarter lap at 11 m/s: about 70 m / 11 m/s
        assert 4.0 < r["path_time"] < 10.0 and np.isfinite(r["energy"])
