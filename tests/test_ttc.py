"""Calspan/TTC loader: formats, unit systems, sign conventions, malformed input.

Expected numbers come from the synthetic generator's own SI channels (what was written must be
read back, through the exact unit factors) and from hand-computed unit conversions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvsjax import UserError
from tvsjax.tiredata import synthetic, ttc

HEADER_NAMES = "ET\tV\tN\tSA\tIA\tP\tFX\tFY\tFZ\tMZ\tTSTC\tSL"
SI_UNITS = "s\tkph\trpm\tdeg\tdeg\tkPa\tN\tN\tN\tN-m\tdegC\tnone"


@pytest.fixture(scope="module")
def runs():
    return synthetic.generate_runs(seed=3, size="small")


@pytest.fixture(scope="module")
def files(runs, tmp_path_factory):
    d = tmp_path_factory.mktemp("ttc")
    out = {}
    for u in ("SI", "USCS"):
        out[("dat", u)] = synthetic.write_dat(d / f"c_{u}.dat", runs["cornering"], units=u)
        out[("mat", u)] = synthetic.write_mat(
            d / f"c_{u}.mat", runs["cornering"], units=u, tireid="SYN10", testid="run1"
        )
    out["db"] = synthetic.write_dat(d / "db.dat", runs["drivebrake"], units="SI")
    return out


def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def _row(sa=1.0, fy=-300.0, fz=-500.0, fx=0.0, sl=0.0):
    return f"0\t40\t300\t{sa}\t0\t82\t{fx}\t{fy}\t{fz}\t1\t40\t{sl}"


@pytest.mark.parametrize("fmt", ["dat", "mat"])
@pytest.mark.parametrize("units", ["SI", "USCS"])
def test_roundtrip_to_si_and_project_signs(files, runs, fmt, units):
    """Every variant reads back the generator's SI channels with the project's signs:
    fz = -FZ (z-down), alpha = -SA (strict SAE SA, FY = -C*SA), slip = SL."""
    d = ttc.load_run(files[(fmt, units)])
    ch = runs["cornering"]
    assert len(d) == ch["FZ"].size
    # .dat keeps 6 significant digits (rel. 5e-6); tolerances are that, not the physics
    np.testing.assert_allclose(d.fz, -ch["FZ"], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(d.fy, ch["FY"], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(d.fx, ch["FX"], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(d.alpha, -ch["SA"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(d.camber, ch["IA"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(d.slip, ch["SL"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(d.speed, ch["V"], rtol=1e-5)
    np.testing.assert_allclose(d.pressure, ch["P"], rtol=1e-5)
    np.testing.assert_allclose(d.temp_surface, ch["TSTC"], rtol=1e-5, atol=1e-4)
    info = d.runs[0]
    assert info.units == units
    assert info.alpha_sign == -1.0 and info.fz_sign == -1.0 and info.slip_sign == 1.0
    assert info.run_type == "cornering"
    assert info.n_dropped == 0
    assert np.all(d.fz > 0)
    # the project's convention: alpha > 0 produces F_y > 0 in the linear range
    lin = np.abs(d.alpha) < math.radians(2)
    assert np.polyfit(d.alpha[lin], d.fy[lin], 1)[0] > 5000


def test_mat_metadata_and_drive_brake_type(files):
    d = ttc.load_run(files[("mat", "SI")])
    assert d.runs[0].tireid == "SYN10" and d.runs[0].testid == "run1"
    db = ttc.load_run(files["db"])
    assert db.runs[0].run_type == "drive-brake"
    # drive/brake: F_x has the sign of the slip ratio in the linear range
    lin = (np.abs(db.slip) < 0.03) & (np.abs(db.alpha) < 0.01)
    assert np.polyfit(db.slip[lin], db.fx[lin], 1)[0] > 5000


def test_uscs_conversion_factors_by_hand(tmp_path):
    """Hand conversions: 100 lb = 444.822 N, 12 psi = 82737.1 Pa, 25 mph = 11.176 m/s,
    8 in = 0.2032 m, 1 ft-lb = 1.35582 N·m, 212 degF = 100 degC, 600 rpm = 62.83 rad/s."""
    names = "ET V N SA IA RL P FX FY FZ MZ TSTC SL".split()
    units = "s mph rpm deg deg in psi lb lb lb ft-lb degF none".split()
    rows = [
        f"{i * 0.01} 25 600 {sa} 1 8 12 {fx} {-40 * sa} -100 1 212 0.01"
        for i, (sa, fx) in enumerate([(1.0, 10.0), (-1.0, 10.0), (2.0, 10.0)] * 5)
    ]
    p = _write(tmp_path / "uscs.dat", ["title", " ".join(names), " ".join(units), *rows])
    d = ttc.load_run(p)
    np.testing.assert_allclose(d.fz, 444.822, rtol=1e-6)
    np.testing.assert_allclose(d.fx, 44.4822, rtol=1e-6)
    np.testing.assert_allclose(d.pressure, 82737.09, rtol=1e-6)
    np.testing.assert_allclose(d.speed, 11.176, rtol=1e-9)
    np.testing.assert_allclose(d.loaded_radius, 0.2032, rtol=1e-9)
    np.testing.assert_allclose(d.mz, 1.3558179, rtol=1e-6)
    np.testing.assert_allclose(d.temp_surface, 100.0, rtol=1e-9)
    np.testing.assert_allclose(d.omega, 62.831853, rtol=1e-6)
    np.testing.assert_allclose(d.camber, math.radians(1.0))
    # FY = -40*SA here: the loader must flip SA
    assert d.runs[0].alpha_sign == -1.0
    np.testing.assert_allclose(d.alpha[0], -math.radians(1.0))
    assert d.runs[0].units == "USCS"


def test_loads_implausible_for_their_unit_are_flagged(tmp_path):
    """A unit row that says lb over numbers in N (1000 "lb" = 4448 N at the 90th percentile)
    is outside FZ_PLAUSIBLE (100-4000 N): the run still loads, with a TireDataWarning and a
    WARNING note naming FZ and the unit; the same numbers labelled N load silently."""
    names = "ET V N SA IA RL P FX FY FZ MZ TSTC SL".split()
    rows = [f"{i * 0.01} 40 300 {sa} 0 20 82 10 {-300 * sa} -1000 1 40 0.01"
            for i, sa in enumerate([1.0, -1.0, 2.0] * 5)]  # fmt: skip
    units_n = "s kph rpm deg deg cm kPa N N N N-m degC none".split()
    ok = _write(tmp_path / "n.dat", ["title", " ".join(names), " ".join(units_n), *rows])
    assert not any("WARNING" in n for n in ttc.load_run(ok).runs[0].notes)
    units_lb = "s kph rpm deg deg cm kPa N N lb N-m degC none".split()
    bad = _write(tmp_path / "lb.dat", ["title", " ".join(names), " ".join(units_lb), *rows])
    with pytest.warns(ttc.TireDataWarning, match=r"FZ looks implausible.*'lb'"):
        d = ttc.load_run(bad)
    assert any(n.startswith("WARNING: ") and "check the unit row of FZ" in n
               for n in d.runs[0].notes)  # fmt: skip
    np.testing.assert_allclose(d.fz, 1000 * 4.4482216152605, rtol=1e-6)


def test_fy_sign_checked_per_file(tmp_path):
    """A file whose FY rises with SA gets alpha = +SA; a run at one SA falls back to SAE."""
    rows_pos = [_row(sa=sa, fy=300 * sa) for sa in np.linspace(-2, 2, 21)]
    d = ttc.load_run(_write(tmp_path / "pos.dat", ["t", HEADER_NAMES, SI_UNITS, *rows_pos]))
    assert d.runs[0].alpha_sign == 1.0
    assert np.all(d.alpha * d.fy >= 0)
    rows_one = [_row(sa=-3.0, fy=900.0) for _ in range(20)]
    d1 = ttc.load_run(_write(tmp_path / "one.dat", ["t", HEADER_NAMES, SI_UNITS, *rows_one]))
    assert d1.runs[0].alpha_sign == -1.0
    assert any("assumed" in n for n in d1.runs[0].notes)
    both = ttc.concat([d, d1])
    assert len(both) == len(d) + len(d1)
    assert list(np.unique(both.run)) == [0, 1] and len(both.runs) == 2


def test_fz_positive_file_not_negated(tmp_path):
    rows = [_row(sa=sa, fy=-300 * sa, fz=500.0) for sa in np.linspace(-2, 2, 21)]
    d = ttc.load_run(_write(tmp_path / "zup.dat", ["t", HEADER_NAMES, SI_UNITS, *rows]))
    assert d.runs[0].fz_sign == 1.0
    np.testing.assert_allclose(d.fz, 500.0)
    assert any("z-up" in n for n in d.runs[0].notes)


def test_nan_rows_dropped_and_counted(tmp_path):
    rows = [_row(sa=sa, fy=-300 * sa) for sa in np.linspace(-2, 2, 21)]
    rows[5] = _row(sa=0.5, fy="NaN")
    d = ttc.load_run(_write(tmp_path / "nan.dat", ["t", HEADER_NAMES, SI_UNITS, *rows]))
    assert len(d) == 20 and d.runs[0].n_dropped == 1
    assert any("dropped 1 row" in n for n in d.runs[0].notes)


def test_sr_fallback_when_no_sl(tmp_path):
    names = HEADER_NAMES.replace("SL", "SR")
    rows = [_row(sa=sa, fy=-300 * sa) for sa in np.linspace(-2, 2, 21)]
    d = ttc.load_run(_write(tmp_path / "sr.dat", ["t", names, SI_UNITS, *rows]))
    assert d.runs[0].slip_channel == "SR"


# --- malformed input: UserError naming file, line/channel, expectation ------------------------


def _bad(tmp_path, name, lines):
    return _write(tmp_path / name, lines)


@pytest.mark.parametrize(
    "case, lines, expect",
    [
        ("header_only.dat", ["t", HEADER_NAMES, SI_UNITS], "no data rows"),
        ("two_lines.dat", ["t", HEADER_NAMES], "expected 3 header lines"),
        (
            "missing_fz.dat",
            ["t", HEADER_NAMES.replace("FZ", "XX"), SI_UNITS, _row()],
            "missing channel(s) FZ",
        ),
        (
            "bad_unit.dat",
            ["t", HEADER_NAMES, SI_UNITS.replace("\tN\tN", "\tfurlong\tN", 1), _row()],
            "channel FX has unknown unit 'furlong'",
        ),
        (
            "non_numeric.dat",
            ["t", HEADER_NAMES, SI_UNITS, _row(), _row(fy="abc"), _row()],
            "line 5, channel FY: non-numeric value 'abc'",
        ),
        (
            "truncated.dat",
            ["t", HEADER_NAMES, SI_UNITS, _row(), _row(), "0\t40\t300\t1.0"],
            "line 6 has 4 values, expected 12",
        ),
        (
            "ragged.dat",
            ["t", HEADER_NAMES, SI_UNITS, _row(), _row() + "\t7", _row()],
            "line 5 has 13 values, expected 12",
        ),
        (
            "units_count.dat",
            ["t", HEADER_NAMES, SI_UNITS.rsplit("\t", 1)[0], _row()],
            "line 3 has 11 units but line 2 has 12",
        ),
        ("wrong.csv", ["a,b"], "unknown file type"),
    ],
)
def test_malformed_dat(tmp_path, case, lines, expect):
    p = _bad(tmp_path, case, lines)
    with pytest.raises(UserError) as exc:
        ttc.load_run(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert expect in msg


def test_truncated_message_says_truncated(tmp_path):
    p = _bad(tmp_path, "t.dat", ["t", HEADER_NAMES, SI_UNITS, _row(), "0\t40"])
    with pytest.raises(UserError, match="truncated file"):
        ttc.load_run(p)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(UserError, match="file not found"):
        ttc.load_run(tmp_path / "nope.dat")
    (tmp_path / "empty.dat").write_text("")
    with pytest.raises(UserError, match="empty.dat: file is empty"):
        ttc.load_run(tmp_path / "empty.dat")
    (tmp_path / "empty.mat").write_bytes(b"")
    with pytest.raises(UserError, match="empty.mat: file is empty"):
        ttc.load_run(tmp_path / "empty.mat")
    (tmp_path / "garbage.mat").write_bytes(b"this is not a mat file at all" * 10)
    with pytest.raises(UserError, match="garbage.mat"):
        ttc.load_run(tmp_path / "garbage.mat")
    with pytest.raises(UserError, match="no tire data files"):
        ttc.load_runs([])


def test_malformed_mat(tmp_path, runs):
    import scipy.io

    ch = runs["cornering"]
    names = list(synthetic.CHANNELS)
    units = [synthetic._FILE_UNITS["SI"][n] for n in names]
    base = {n: ch[n][:, None] for n in names}
    chan = {"name": np.array(names, dtype=object), "units": np.array(units, dtype=object)}

    def save(name, mdict):
        p = tmp_path / name
        scipy.io.savemat(p, mdict)
        return p

    p = save("nochan.mat", dict(base))
    with pytest.raises(UserError, match="nochan.mat: no 'channel' variable"):
        ttc.load_run(p)
    m = dict(base, channel=chan)
    del m["FY"]
    with pytest.raises(UserError, match="channel FY is listed in 'channel' but has no vector"):
        ttc.load_run(save("nofy.mat", m))
    m = dict(base, channel=chan)
    m["FX"] = m["FX"][:-7]
    with pytest.raises(UserError, match=r"channel FX has \d+ samples, expected \d+"):
        ttc.load_run(save("short.mat", m))
    names2 = [n for n in names if n != "FZ"]
    m = {n: ch[n][:, None] for n in names2}
    m["channel"] = {
        "name": np.array(names2, dtype=object),
        "units": np.array([synthetic._FILE_UNITS["SI"][n] for n in names2], dtype=object),
    }
    with pytest.raises(UserError, match="missing channel"):
        ttc.load_run(save("nofz.mat", m))
