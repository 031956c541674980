"""Synthetic Calspan-like runs: the truth tire's characteristics, the run programme, the files.

Expected numbers: the ranges PER reports for its FSAE tire on the Calspan belt (TVS_SPEC 4,
and the brief: C 14-30 kN/rad, k_x 9-45 kN over 200-1100 N), closed forms of the Magic
Formula (slope at the origin = B·C·D = K, peak = D), and the TTC file conventions (TVS_SPEC 8).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from tvsjax import UserError
from tvsjax.tiredata import synthetic, ttc

LOADS = np.array([200.0, 450.0, 700.0, 900.0, 1100.0])


@pytest.fixture(scope="module")
def truth():
    return synthetic.TruthTire()


def test_truth_load_dependence_in_fsae_calspan_ranges(truth):
    muy = truth.mu_y(LOADS)
    mux = truth.mu_x(LOADS)
    c = truth.cornering_stiffness(LOADS)
    kx = truth.kx(LOADS)
    assert np.all((muy >= 2.1) & (muy <= 3.0)) and np.all(np.diff(muy) < 0)
    assert np.all((mux >= 2.7) & (mux <= 3.4)) and np.all(np.diff(mux) < 0)
    assert 13_000 < c[0] < 16_000 and 29_000 < c[-1] < 31_000 and np.all(np.diff(c) > 0)
    assert 8_500 < kx[0] < 11_000 and 43_000 < kx[-1] < 46_000 and np.all(np.diff(kx) > 0)
    # camber lowers friction and stiffness (|gamma| terms)
    g = math.radians(4)
    assert np.all(truth.mu_y(LOADS, g) < muy) and np.all(truth.cornering_stiffness(LOADS, g) < c)


def test_truth_closed_forms(truth):
    """dFy/dalpha at the shifted origin = K_y, dFx/dkappa = K_x, peaks = mu*Fz (MF: B*C*D = K,
    max of D*sin(.) = D); no slip ratio leaves F_y pure, no slip angle leaves F_x pure."""
    fz = 700.0
    h = 1e-6
    a0 = -truth.pHy1
    svy = fz * truth.pVy1
    dfy = (truth.pure_fy(fz, a0 + h) - truth.pure_fy(fz, a0 - h)) / (2 * h)
    np.testing.assert_allclose(dfy, truth.cornering_stiffness(fz), rtol=1e-6)
    k0 = -truth.pHx1
    dfx = (truth.pure_fx(fz, k0 + h) - truth.pure_fx(fz, k0 - h)) / (2 * h)
    np.testing.assert_allclose(dfx, truth.kx(fz), rtol=1e-6)
    a = np.linspace(0, 0.3, 3001)
    np.testing.assert_allclose((truth.pure_fy(fz, a) - svy).max(), truth.mu_y(fz) * fz, rtol=1e-5)
    s = np.linspace(0, 0.3, 3001)
    np.testing.assert_allclose(truth.pure_fx(fz, s).max(), truth.mu_x(fz) * fz, rtol=1e-5)
    fx, fy = truth.forces(fz, a, 0.0 * a)
    np.testing.assert_allclose(fy, truth.pure_fy(fz, a), rtol=1e-12)
    fx, fy = truth.forces(fz, 0.0 * s, s)
    np.testing.assert_allclose(fx, truth.pure_fx(fz, s), rtol=1e-12)
    # combined slip reduces each force (cosine weighting functions <= 1)
    fxc, fyc = truth.forces(fz, math.radians(6), 0.1)
    assert fxc < truth.pure_fx(fz, 0.1) and fyc < truth.pure_fy(fz, math.radians(6))


def test_truth_odd_symmetry_without_offsets(truth):
    sym = dataclasses.replace(truth, pHy1=0.0, pVy1=0.0, pHx1=0.0, pEx4=0.0, rVy1=0.0)
    a = np.linspace(-0.25, 0.25, 51)[:, None]
    s = np.linspace(-0.2, 0.2, 41)[None, :]
    fx, fy = sym.forces(600.0, a, s)
    fxm, fym = sym.forces(600.0, -a, -s)
    np.testing.assert_allclose(fxm, -fx, atol=1e-9)
    np.testing.assert_allclose(fym, -fy, atol=1e-9)


def test_run_programme_and_sae_signs():
    runs = synthetic.generate_runs(seed=1, size="small")
    c, db = runs["cornering"], runs["drivebrake"]
    for ch in (c, db):
        assert set(ch) == set(synthetic.CHANNELS)
        np.testing.assert_allclose(np.diff(ch["ET"]), 1 / synthetic.FS)  # 100 Hz
        assert np.median(ch["FZ"]) < 0  # SAE z-down: compression negative
    # cornering: sweeps to +-12 deg at each nominal load and at cambers 0 and 4 deg
    assert np.rad2deg(c["SA"]).max() > 11.5 and np.rad2deg(c["SA"]).min() < -11.5
    ia, n_ia = np.unique(np.round(np.rad2deg(c["IA"])), return_counts=True)
    assert set(ia[n_ia > 500]) == {0.0, 4.0}  # (the rest: camber ramps between test points)
    fz = -c["FZ"]
    for load in synthetic.NOMINAL_LOADS:
        assert np.sum(np.abs(fz - load) < 0.025 * load) > 200
    # FY against SA: negative slope (strict SAE SA, TVS_SPEC 8 "check the sign")
    lin = np.abs(c["SA"]) < math.radians(2)
    assert np.polyfit(c["SA"][lin], c["FY"][lin], 1)[0] < 0
    # drive/brake: SL sweeps +-0.18 at SA 0 and -4 deg
    assert db["SL"].max() > 0.17 and db["SL"].min() < -0.17
    sa, n_sa = np.unique(np.round(np.rad2deg(db["SA"])), return_counts=True)
    assert set(sa[n_sa > 500]) == {0.0, -4.0}


def test_noise_free_files_carry_the_truth_forces(tmp_path, truth):
    """With noise=0, what the loader reads back is exactly the truth tire at the recorded
    inputs (quantised to the .dat's 6 significant digits)."""
    paths = synthetic.generate(tmp_path, seed=0, size="small", noise=0.0, formats=("mat",))
    d = ttc.load_runs(paths)
    fx, fy = truth.forces(d.fz, d.alpha, d.slip, d.camber)
    np.testing.assert_allclose(d.fx, fx, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(d.fy, fy, rtol=1e-9, atol=1e-7)


def test_generate_is_deterministic_and_seeded(tmp_path):
    a = synthetic.generate(tmp_path / "a", seed=5, size="small", units=("USCS",))
    b = synthetic.generate(tmp_path / "b", seed=5, size="small", units=("USCS",))
    c = synthetic.generate(tmp_path / "c", seed=6, size="small", units=("USCS",))
    assert [p.name for p in a] == ["synth_cornering_USCS.dat", "synth_drivebrake_USCS.dat"]
    for pa, pb, pc in zip(a, b, c, strict=True):
        assert pa.read_bytes() == pb.read_bytes()
        assert pa.read_bytes() != pc.read_bytes()
    doc = json.loads((tmp_path / "a" / "truth.json").read_text())
    assert doc["seed"] == 5 and doc["params"]["pDy1"] == synthetic.TruthTire().pDy1


def test_generate_rejects_bad_options(tmp_path):
    with pytest.raises(UserError, match="format must be"):
        synthetic.generate(tmp_path, formats=("csv",))
    with pytest.raises(UserError, match="units must be"):
        synthetic.generate(tmp_path, units=("imperial",))
    with pytest.raises(UserError, match="size must be"):
        synthetic.generate(tmp_path, size="huge")
    assert not any(tmp_path.iterdir())
