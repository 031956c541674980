"""Smoke runs of the benchmark scripts (tiny sizes): they run and agree with NumPy."""

from __future__ import annotations

import importlib.util
import json
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_tire_smoke(tmp_path):
    rep = _load("bench_tire").main(["--out", str(tmp_path), "--n", "2000", "--repeats", "1"])
    # float32 JAX vs float64 NumPy on forces up to ~3 kN: agreement to float32 round-off
    assert rep["max_abs_difference_N"] < 0.5
    assert json.loads((tmp_path / "bench_tire.json").read_text())["n_tires"] == 2000


def test_bench_closed_loop_smoke(tmp_path):
    rep = _load("bench_closed_loop").main(["--out", str(tmp_path), "--smoke"])
    for row in rep["jax_differentiable"] + rep["jax_exact_allocator_callback"]:
        assert row["car_steps_per_s"] > 0 and row["numerical_failures"] == 0
    assert (tmp_path / "bench_closed_loop.json").exists()


def test_allocator_recorded_smoke(tmp_path):
    # issue 3 targets on problems recorded from closed-loop runs (float32 and float64)
    rep = _load("allocator_recorded").main(["--out", str(tmp_path), "--smoke"])
    for r in (rep["float32"], rep["float64"]):
        assert r["vs_exact_qp"]["max_torque_err_Nm"] <= 1e-3
        assert r["vs_exact_lp"]["max_gap_rel_box_force"] <= 5e-3
        assert r["vs_exact_lp"]["max_yaw_residual_where_lp_meets_equality_rad_s2"] <= 1e-3
        assert r["max_bound_violation_Nm"] <= 1e-4 and r["max_power_violation_W"] <= 1.0
        assert r["non_finite_values"] == 0
