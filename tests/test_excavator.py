"""Seed 002 excavator (experiments/seed002_excavator.py): properties the seed states (ch. 4)
and the exactness of the qpsolvers solutions against an independent closed form."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture(scope="module")
def exc():
    spec = importlib.util.spec_from_file_location(
        "seed002_excavator", EXPERIMENTS / "seed002_excavator.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ANGLES = (5.0, 15.0, 20.0, 25.0, 35.0, 45.0)


_CACHE: dict = {}


def _diag(exc, case):
    """(G, seed solution, min-max solution, z, closed-form solution, z) on γ1 = γ2 = ANGLES."""
    if case not in _CACHE:
        v1, v2, k = exc.CASES[case]
        out = []
        for g in ANGLES:
            Gm = exc.g_matrix(g, g, v1, v2)
            fs = exc.solve_seed(Gm, k)
            fm, zm = exc.solve_minmax(Gm, f0=fs)
            fc, zc = exc.minmax_closed_form(Gm)
            out.append((Gm, fs, fm, zm, fc, zc))
        _CACHE[case] = out
    return _CACHE[case]


def test_solutions_satisfy_the_force_balance(exc):
    """G f = F (seed eq 3.5) and the script's bounds hold for both objectives."""
    for Gm, fs, fm, *_ in _diag(exc, "middle"):
        for f in (fs, fm):
            np.testing.assert_allclose(Gm @ f, exc.F_VEC, atol=1e-6 * exc.N_MAX)
            assert np.all(f >= exc.LB - 1e-6) and np.all(f <= exc.UB * (1 + 1e-9))


def test_seed_objective_t1_stays_low_until_t2_saturates(exc):
    """Seed ch. 4 (Fig 4.2, CoG in the middle, objective T1/N1): "the algorithm is able to keep
    the traction force T1 close to zero ... As soon as T2 has reached its maximum value, T1
    starts to increase as well"."""
    for _, fs, *_ in _diag(exc, "middle"):
        t1, t2 = fs[0], fs[2]
        if t2 < exc.T_MAX * (1 - 1e-6):
            assert t1 == pytest.approx(exc.LB[0], abs=1e-3)  # at its lower bound 0.1 N
        else:
            assert t1 > 100.0
    sat = [fs[2] >= exc.T_MAX * (1 - 1e-6) for _, fs, *_ in _diag(exc, "middle")]
    assert not sat[0] and sat[-1]  # saturation sets in somewhere inside 5..45 deg
    assert sat == sorted(sat)  # and stays


def test_minmax_equal_utilisations_where_no_bound_is_active(exc):
    """Min-max of two ratios on a one-dof feasible line: where neither traction bound is
    active the optimum equalises T1/N1 = T2/N2; and it never exceeds the seed objective's
    peak ratio (it is the minimum of that maximum)."""
    seen_free = False
    for _, fs, fm, zm, _fc, _zc in _diag(exc, "middle"):
        free = np.all(fm[[0, 2]] < exc.T_MAX * (1 - 1e-6)) and np.all(fm[[0, 2]] > 1.0)
        r1, r2 = fm[0] / fm[1], fm[2] / fm[3]
        if free:
            seen_free = True
            assert r1 == pytest.approx(r2, rel=1e-7)
        assert zm <= max(fs[0] / fs[1], fs[2] / fs[3]) + 1e-9
    assert seen_free


@pytest.mark.parametrize("case", ["middle", "rear", "front"])
def test_minmax_qpsolvers_matches_closed_form(exc, case):
    """The Dinkelbach/qpsolvers optimum equals the closed form (independent derivation)."""
    for _, _, _fm, zm, _fc, zc in _diag(exc, case):
        assert zm == pytest.approx(zc, rel=1e-7, abs=1e-9)


def test_n1_decreases_at_high_angles(exc):
    """Seed ch. 4: "the normal force N1 starts to decrease for high angles"."""
    n1 = [fs[1] for _, fs, *_ in _diag(exc, "middle")]
    assert n1[-1] < n1[3] < n1[0]


def test_flat_ground_is_infeasible_with_the_scripts_bounds(exc):
    """γ1 = γ2 = 0: eq 3.1 reads T1 + T2 = F_x = 0, impossible with T_i ≥ 0.1 N."""
    Gm = exc.g_matrix(0.0, 0.0, *exc.CASES["middle"][:2])
    assert exc.solve_seed(Gm, 1) is None
    assert exc.minmax_closed_form(Gm)[0] is None


def test_excavator_smoke(exc, tmp_path, capsys):
    assert exc.main(["--smoke", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    names = {p.name for p in tmp_path.iterdir()}
    for f in ("fig4_1_middle_seed.png", "fig4_1_middle_minmax.png", "fig4_2_middle.png",
              "figB1_rear_seed.png", "figB2_rear.png", "figB3_front_seed.png", "figB4_front.png",
              "excavator.json"):
        assert f in names
    s = json.loads((tmp_path / "excavator.json").read_text())
    assert s["cases"]["middle"]["minmax_vs_closed_form_max_abs_gap"] < 1e-6
