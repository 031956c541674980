"""Smoke runs of the issue-12 experiment scripts (their `--smoke` sizes).

All three compile a reverse-mode closed loop or start CLI processes that do (~100 s of CPU
each on a 2-core machine), so they are marked slow; the library code they drive is exercised
in the default run by tests/test_fuzz.py, tests/test_validity.py, tests/test_standstill.py
and tests/test_gradients_limit.py.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_fuzz_envelope_smoke(tmp_path):
    assert _load("fuzz_envelope").main(["--smoke", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["smoke"] is True and s["n_cases"] == 16 == s["n_planned"]
    assert sum(s["status_counts"].values()) == 16
    assert sum(k["n"] for k in s["per_kind"].values()) == 16
    assert s["non_finite"] == {"states": 0, "kpis": 0, "gradients": 0}
    assert s["status_inconsistent"] == 0


@pytest.mark.slow
def test_gradient_limit_study_smoke(tmp_path):
    assert _load("gradient_limit_study").main(["--smoke", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert {r["case"] for r in s["rows"]} == {"smooth", "antiwindup"}
    for r in s["rows"]:
        assert set(r["central"]) == {f"{h:.0e}" for h in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6,
                                                           1e-7, 1e-8)}


@pytest.mark.slow
def test_kill_trials_smoke(tmp_path):
    assert _load("kill_trials").main(["--smoke", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "trials.json").read_text())
    for job in ("tune", "sweep"):
        assert s["jobs"][job]["n"] == 1 and s["jobs"][job]["identical"] == 1
        # the kill landed after a committed step/part and before the final output
        (trial,) = s["jobs"][job]["trials"]
        assert trial["killed_mid_run"] and 1 <= trial["killed_at_unit"] <= trial["units"]
