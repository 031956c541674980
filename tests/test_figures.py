"""Figures (issue 13 item 3, issue 9): built on matplotlib.figure.Figure without touching the
global backend, the fixes of the issue (legends, no r_ref for the no-TV car, no autoscale into
round-off, an unchanged spline visible, extrapolation marked), and the yaw-moment authority
diagram checked against closed forms."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import types

import numpy as np
import pytest

from tvsjax.app import figures as F
from tvsjax.controller import ControllerParams

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _trace(n=200, r=None, ay=None, v=10.0):
    """A synthetic `Trace`-like object: every field the figures read."""
    t = np.linspace(0.015, 3.0, n)
    r = np.full(n, 0.3) if r is None else r
    ay = np.full(n, 3.0) if ay is None else ay
    w = np.ones((n, 4))
    return types.SimpleNamespace(
        t=t, x=v * t, y=0.1 * t**2, vx=np.full(n, v), vy=np.zeros(n), r=r, ax=np.zeros(n),
        ay=ay, delta=np.full(n, 0.05), r_ref=r + 0.01, r_des=r + 0.05, power=np.full(n, 5e3),
        energy=5e3 * t, target_speed=np.full(n, v), torque=w, lb=-w, ub=w, slip=0 * w,
        alpha=0 * w, utilisation=0.5 * w,
    )  # fmt: skip


def test_library_never_switches_the_backend():
    """No `matplotlib.use` in the figure, report and export code, and building and saving
    figures neither imports pyplot nor changes the backend a notebook chose."""
    for p in [*(ROOT / "tvsjax" / "app").rglob("*.py"), ROOT / "tvsjax" / "plots.py",
              *(ROOT / "tvsjax" / "export").rglob("*.py")]:  # fmt: skip
        assert "matplotlib.use(" not in p.read_text(), p
        assert "import matplotlib.pyplot" not in p.read_text(), p
    code = (
        "import sys, types, numpy as np, matplotlib\n"
        "matplotlib.rcParams['backend'] = 'svg'\n"
        "from tvsjax.app import figures as F\n"
        "n = 50; t = np.linspace(0, 1, n); z = np.zeros(n); w = np.zeros((n, 4))\n"
        "tr = types.SimpleNamespace(t=t, x=t, y=z, vx=z + 5, vy=z, r=z, r_ref=z, r_des=z, ay=z,\n"
        "    ax=z, delta=z, power=z, energy=z, target_speed=z + 5, torque=w, lb=w, ub=w,\n"
        "    slip=w, alpha=w, utilisation=w)\n"
        "import tempfile, os; d = tempfile.mkdtemp()\n"
        "F.all_figures('run', tr, d, extra=True, wheelbase=1.5)\n"
        "assert matplotlib.rcParams['backend'] == 'svg', matplotlib.rcParams['backend']\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "print(sorted(os.listdir(d)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(sorted(
        ["gg.png", "path.png", "power.png", "slips.png", "speed.png", "torques.png",
         "understeer.png", "utilisation.png", "yaw_rate.png"]))  # fmt: skip


def _labels(ax):
    return [h.get_label() for h in ax.get_legend().legend_handles]


def test_yaw_rate_legend_and_no_reference_for_the_no_tv_car():
    fig = F.yaw_rate_figure([("TV", _trace()), ("no TV (equal)", _trace())])
    ax = fig.axes[0]
    assert _labels(ax) == ["TV: r", "TV: r_ref", "TV: r_des", "no TV (equal): r"]
    assert [ln.get_linestyle() for ln in ax.lines] == ["-", "--", ":", "-"]
    # an explicit flag works for any label
    fig = F.yaw_rate_figure([("baseline", _trace(), False)])
    assert _labels(fig.axes[0]) == ["baseline: r"]


def test_yaw_rate_of_a_straight_run_is_not_autoscaled_into_round_off():
    n = 200
    noise = 1e-8 * np.sin(np.arange(n))
    fig = F.yaw_rate_figure([("TV", _trace(r=noise))])
    lo, hi = fig.axes[0].get_ylim()
    assert hi - lo == pytest.approx(F.YAW_MIN_SPAN) and lo == pytest.approx(-hi)
    # a real signal keeps matplotlib's own limits
    fig = F.yaw_rate_figure([("TV", _trace(r=np.linspace(0, 1.0, n)))])
    lo, hi = fig.axes[0].get_ylim()
    assert hi - lo > 1.0


def test_power_has_two_panels_with_legends_not_twin_axes():
    fig = F.power_figure([("TV", _trace()), ("no TV", _trace())])
    assert len(fig.axes) == 2
    assert fig.axes[0].get_ylabel() == "battery power [kW]"
    assert fig.axes[1].get_ylabel() == "battery energy [kJ]"
    for ax in fig.axes:
        assert _labels(ax) == ["TV", "no TV"]
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), 5.0)  # 5 kW


def test_path_draws_the_reference_first():
    ref = (np.linspace(0, 30, 50), np.zeros(50))
    fig = F.path_figure([("TV", _trace())], ref)
    ax = fig.axes[0]
    assert _labels(ax) == ["reference path", "TV"]
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), ref[0])
    assert ax.yaxis_inverted()  # y to the right, seen from above


def test_speed_gg_and_understeer_closed_forms():
    tr = _trace()
    fig = F.speed_figure([("TV", tr)])
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), 10.0)  # |V| = hypot(10, 0)
    fig = F.gg_figure([("TV", tr)])
    run = [ln for ln in fig.axes[0].lines if ln.get_label() == "TV"][0]
    np.testing.assert_allclose(run.get_xdata(), 3.0 / F.G)  # a_y in g
    fig = F.understeer_figure([("TV", tr)], wheelbase=1.5)
    kin = [ln for ln in fig.axes[0].lines if ln.get_label() == "TV: L·r/V"][0]
    np.testing.assert_allclose(kin.get_ydata(), np.rad2deg(1.5 * 0.3 / 10.0))  # L r / V


def test_spline_unchanged_curve_stays_visible():
    cp = ControllerParams.per22()
    fig = F.spline_figure([("PER baseline", cp), ("tuned", cp)])
    top, bottom = fig.axes
    labels = _labels(top)
    assert labels == ["PER baseline", "tuned (unchanged: equal to PER baseline)"]
    base, tuned = [ln for ln in top.lines if ln.get_label() in labels]
    assert base.get_linewidth() > 3 * tuned.get_linewidth() and tuned.get_linestyle() == "--"
    np.testing.assert_array_equal(bottom.lines[0].get_ydata(), 0.0)
    lo, hi = bottom.get_ylim()
    assert hi - lo >= 0.02


def test_extrapolated_part_of_a_fit_is_marked():
    x = np.linspace(0, 2000, 101)
    fig = F.curve_with_data_range_figure(
        x, [("cubic μ_y", lambda f: 3.6 - 3.9e-3 * f)], (200.0, 1200.0),
        xlabel="F_z [N]", ylabel="μ_y [-]", title="t")  # fmt: skip
    ax = fig.axes[0]
    solid, dotted = ax.lines
    xs, xd = solid.get_xdata(), dotted.get_xdata()
    assert np.nanmin(xs) >= 200 and np.nanmax(xs) <= 1200
    assert np.nanmin(xd) < 200 and np.nanmax(xd) > 1200 and dotted.get_linestyle() == ":"
    assert "cubic μ_y, extrapolated" in _labels(ax)


def test_files_written_atomically_as_png(tmp_path):
    names = F.all_figures("run", _trace(), tmp_path)
    assert names == ["path.png", "yaw_rate.png", "torques.png", "slips.png",
                     "utilisation.png", "power.png"]  # fmt: skip
    for n in names:
        assert (tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    from tvsjax import plots  # the old module name still works

    assert plots.all_figures is F.all_figures


# --- the yaw-moment authority diagram ------------------------------------------------------------


@pytest.fixture(scope="module")
def authority():
    from tvsjax.app import authority

    return authority.authority_map()  # the report's grid: compiled once per session


def test_authority_straight_line_is_symmetric_and_hits_the_motor_limit(authority):
    """At a_y = 0 (straight, coasting) left and right are mirror images, so the range is
    symmetric; at 10 m/s the slip and power limits do not bind (F_x,max/C_T2F > T_max on every
    wheel), so the largest moment is the motor torque limit on every wheel with the sign of
    its arm: ΔM_z = T_max·Σ|x_i|·C_T2F,i with the arms of TVS_SPEC 7 at the steering model's
    straight-ahead toe (x = 0 mm: θ_r = S4, θ_l = −S4, S4 = 0.1061°, TVS_SPEC 2):
    x_fl = s_f cos θ_l + l_f sin θ_l, x_fr = −s_f cos θ_r + l_f sin θ_r, x_rl,rr = ±s_r."""
    from tvsjax import tire
    from tvsjax.controller import estimated_loads

    m = authority
    i0 = int(np.argmin(np.abs(m.ay)))
    np.testing.assert_allclose(m.mz_max[:, i0], -m.mz_min[:, i0], rtol=1e-4)
    cp = ControllerParams.per22()
    k = int(np.argmin(np.abs(m.speed - 10.0)))
    fz = estimated_loads(cp, 10.0, 0.0, 0.0)
    fxm = np.asarray(cp.mu_factor_x * tire.fx_max(cp.tire, fz, np.zeros(4), cp.k_limit))
    assert np.all(fxm / np.asarray(cp.c_t2f) > float(cp.t_max))
    g = cp.geometry
    sf, sr, lf = float(g.sf), float(g.sr), float(g.lf)
    th = np.deg2rad(0.1061)
    arms = np.abs([sf * np.cos(-th) + lf * np.sin(-th), -sf * np.cos(th) + lf * np.sin(th), sr, sr])
    expect = float(cp.t_max) * float(np.sum(arms * np.asarray(cp.c_t2f)))
    assert m.mz_max[k, i0] == pytest.approx(expect, rel=1e-4)
    assert m.valid[k, i0] and m.steer_wheel[k, i0] == pytest.approx(0.0, abs=1e-6)


def test_authority_shrinks_with_lateral_load_and_figure(authority):
    m = authority
    k = int(np.argmin(np.abs(m.speed - 15.0)))
    ok = m.valid[k]
    # unloading the inner wheels lowers their slip limits: less authority at high a_y
    assert m.mz_max[k, ok][-1] < 0.8 * m.mz_max[k, ok][0]
    assert np.all(np.isfinite(m.mz_max)) and np.all(m.mz_max >= m.mz_min)
    from tvsjax.app.authority import authority_figure

    fig = authority_figure(m)
    assert fig.axes[0].get_xlabel() == "speed V [m/s]"
    assert F.png_bytes(fig)[:8] == b"\x89PNG\r\n\x1a\n"
