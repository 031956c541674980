"""Traction control of seed 002 (tvsjax.traction): estimation, SRC, SMC, MFC, MTTE steps and
the closed loop (experiment smoke)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax.traction import (
    MODES,
    SpeedEstimatorParams,
    TractionInput,
    TractionMode,
    TractionParams,
    TractionState,
    estimate_speed,
    slip_ratio,
    traction_step,
)

TP = TractionParams.per22()
R = float(TP.r_eff)
DT = 0.015
FZ = jnp.full(4, 700.0)


@eqx.filter_jit
def _step(p, st, inp):
    return traction_step(p, st, inp, DT, TractionMode.SRC)


def _inp(omega, ax=0.0, torque=0.0, fz=FZ):
    return TractionInput(omega=jnp.broadcast_to(jnp.asarray(omega, float), (4,)),
                         ax=jnp.asarray(ax, float), yaw_rate=jnp.asarray(0.0),
                         fz=jnp.asarray(fz, float),
                         torque_prev=jnp.broadcast_to(jnp.asarray(torque, float), (4,)))


def _run(p, omegas, ax=0.0, torque=0.0, v0=0.0):
    st = TractionState.initial(v0)
    outs = []
    for om in omegas:
        st, out = _step(p, st, _inp(om, ax, torque))
        outs.append(out)
    return st, outs


def test_slip_ratio_seed_eq_2_1():
    """λ = (V_w − V)/max(V_w, V, ε) (seed eq 2.1), ε = 0.1 m/s."""
    p = SpeedEstimatorParams.per22()
    vw = jnp.asarray([11.0, 0.0, 0.05, 9.0])
    v = jnp.asarray([10.0, 0.0, 0.0, 10.0])
    lam = slip_ratio(p, vw / R, R, v)
    np.testing.assert_allclose(np.asarray(lam), [1 / 11, 0.0, 0.5, -0.1], rtol=1e-5, atol=1e-7)
    g = jax.grad(lambda w: slip_ratio(p, w, R, jnp.zeros(4)).sum())(jnp.zeros(4))
    assert np.all(np.isfinite(np.asarray(g)))


def test_speed_estimator_free_rolling_and_spinning():
    """Free rolling, estimate above the wheels: it converges to the wheel speed (gain_down;
    wheels below the estimate are trusted). All four wheels spinning at
    twice the true speed: the estimate follows the accelerometer (gain_up only lets it drift
    slowly), far below the wheel speed."""
    p = SpeedEstimatorParams.per22()
    v = jnp.asarray(12.0)
    for _ in range(20):
        v = estimate_speed(p, v, jnp.full(4, 10.0 / R), R, 0.0, 0.0, DT)
    assert float(v) == pytest.approx(10.0, rel=1e-4)
    v_true, v = 10.0, jnp.asarray(10.0)
    a = 2.0
    for _ in range(40):  # 0.6 s
        v_true += a * DT
        v = estimate_speed(p, v, jnp.full(4, 2.0 * v_true / R), R, 0.0, a, DT)
    # drift bound: gain_up = 0.02 per step pulls towards 2 v_true: ≲ 40·0.02 of the gap
    assert abs(float(v) - v_true) < 0.55 * v_true
    assert float(v) < 2.0 * v_true * 0.8


def test_src_no_interference_below_target_and_anti_windup():
    """Slip below target: the cap is T_max (seed §2.1.1: no interference). Sustained large
    slip: the integral is clamped to [0, T_max] (anti-windup), and when the slip drops the
    cap returns to T_max within T_max/(K_i·|e|) + a few steps, not after an unwinding of the
    whole accumulated integral."""
    _, outs = _run(TP, [10.0 / R] * 10, v0=10.0)
    assert np.allclose(np.asarray(outs[-1].cap), float(TP.t_max))
    # 0.45 s of λ > 0.27 (the estimate creeps up from 10 m/s at gain_up): unclamped, the
    # integral would reach K_i·Σ e·dt > 50 N·m
    st, outs = _run(TP, [20.0 / R] * 30, v0=10.0)
    assert np.all(np.asarray(outs[-1].slip) > 0.25)
    np.testing.assert_allclose(np.asarray(st.src_int), float(TP.t_max))
    assert np.allclose(np.asarray(outs[-1].cap), 0.0)
    e = 0.0 - float(TP.src.target)
    n_rec = int(np.ceil(float(TP.t_max) / (float(TP.src.k_i) * abs(e)) / DT)) + 3
    st2 = st
    v_est = float(st.v_est)
    for _ in range(n_rec):
        st2, out = _step(TP, st2, _inp(v_est / R))
        v_est = float(st2.v_est)
    assert np.allclose(np.asarray(out.cap), float(TP.t_max))


def test_smc_friction_estimate_eq_2_20():
    """μ̂ = (M − J ω̇)/(r N) (eq 2.20): a synthetic wheel with J ω̇ = M − r μ N, μ = 0.4,
    constant ω̇; after the low-pass transient μ̂ = 0.4."""
    mu, torque = 0.4, 10.0
    M = np.asarray(TP.gear) * torque  # (4,): the rear gear ratio differs
    dom = (M - R * mu * 700.0) / float(TP.j_wheel)
    om = 20.0 + dom[None, :] * DT * np.arange(80)[:, None]
    st, outs = _run(TP, om, torque=torque, v0=20.0 * R)
    np.testing.assert_allclose(np.asarray(outs[-1].mu_hat), mu, rtol=1e-3)


def test_smc_reduces_torque_above_target_slip():
    """Eq 2.19: at the same friction estimate, a slip above λ_d gives less torque than one
    below it (the −η sat(s/ψ) term)."""
    st = TractionState.initial(10.0)
    st = eqx.tree_at(lambda s: (s.mu_hat, s.initialised, s.omega_f),
                     st, (jnp.full(4, 0.5), jnp.asarray(1.0), jnp.full(4, 12.0 / R)))
    caps = []
    for vw in (10.2, 13.0):  # λ ≈ 0.02 and 0.23
        s2 = eqx.tree_at(lambda s: s.omega_f, st, jnp.full(4, vw / R))
        _, out = _step(TP, s2, _inp(vw / R))
        caps.append(np.asarray(out.caps[MODES.index(TractionMode.SMC)]))
    assert np.all(caps[1] < caps[0])


def test_mtte_eq_2_24_steady_state():
    """Constant torque and wheel acceleration (filters settled): the cap is
    M_max/gear = (J/(α m r²) + 1)(M − J ω̇)/gear (eqs 2.24-2.25)."""
    torque = 8.0
    dom = 5.0
    om = 10.0 + dom * DT * np.arange(150)
    _, outs = _run(TP, om, torque=torque, v0=10.0 * R)
    g, J = np.asarray(TP.gear), float(TP.j_wheel)
    m = 700.0 / 9.81
    M = g * torque
    F_d = M / R - J * dom / R
    expect = (J / (float(TP.mtte.alpha) * m * R * R) + 1.0) * R * F_d / g
    expect = np.clip(np.maximum(expect, float(TP.mtte.t_floor)), 0, float(TP.t_max))
    got = np.asarray(outs[-1].caps[MODES.index(TractionMode.MTTE)])
    np.testing.assert_allclose(got, expect, rtol=2e-3)


def test_mfc_detects_a_spinning_wheel():
    """A wheel that follows the nominal no-slip model (ω̇ = M/(J + m r²)) keeps T_max; one
    that spins up ten times faster is cut back (seed §2.2.4)."""
    torque = 10.0
    g, J = float(TP.gear[0]), float(TP.j_wheel)
    m = 700.0 / 9.81
    dom_model = g * torque / (J + m * R * R)
    k = MODES.index(TractionMode.MFC)
    for factor, cut in ((1.0, False), (10.0, True)):
        om = 10.0 + factor * dom_model * DT * np.arange(30)
        _, outs = _run(TP, om, torque=torque, v0=10.0 * R)
        cap = float(np.asarray(outs[-1].caps[k])[0])
        assert (cap < float(TP.t_max) - 1.0) == cut


def test_every_mode_finite_at_standstill_and_zero_load():
    """Standstill, zero loads, zero torque: every cap, estimate and gain gradient is finite."""
    st = TractionState.initial(0.0)
    inp = _inp(0.0, fz=jnp.zeros(4))
    _, out = _step(TP, st, inp)
    for leaf in jax.tree.leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))

    def f(p):
        s, o = traction_step(p, st, inp, DT, TractionMode.SRC)
        s, o = traction_step(p, s, _inp(1.0, torque=5.0, fz=jnp.zeros(4)), DT,
                             TractionMode.SRC)
        return jnp.sum(o.caps)

    grads = eqx.filter_jit(jax.grad(f))(TP)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_closed_loop_src_limits_slip_on_low_mu():
    """The closed loop (tvsjax.traction.loop) without the slip-min program (one small
    compile): PER's T_SL alone vs SRC on a low-μ launch, 0.3 s. T_SL comes from the dry-road
    tire model, so the wheels spin up; SRC holds the plant's slip ratio far lower. Finite."""
    from tvsjax import manoeuvres as man_mod
    from tvsjax.traction.loop import LoopScenario, run_batch, variant

    man = man_mod.make(duration=0.3, v0=0.0, pedal=((0.0,), (1.0,), (1.0,)), mu_road=0.5)
    scs = [LoopScenario.default(man, variant(m)) for m in (TractionMode.NONE, TractionMode.SRC)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scs)
    tr = run_batch(batch, 0.3, include_slipmin=False)
    for leaf in jax.tree.leaves(tr):
        assert np.all(np.isfinite(np.asarray(leaf)))
    slip = np.asarray(tr.slip_est)
    assert slip[0, -1].mean() > 0.5  # T_SL alone: spinning
    assert slip[1, -1].mean() < 0.5 * slip[0, -1].mean()
    cap = np.asarray(tr.cap)
    assert np.all(cap[0] == float(TP.t_max)) and cap[1].min() < float(TP.t_max)
    assert np.all(np.asarray(tr.torque)[1] <= cap[1] + 1e-4)


@pytest.mark.slow
def test_closed_loop_comparison_smoke(tmp_path, capsys):
    """The comparison experiment's smoke size (2 scenarios × 3 variants, 0.45 s, one compiled
    call): files written, everything finite, and SRC holds the slip closer to its target than
    PER's T_SL limit alone on the low-μ launch (where T_SL, computed from the dry-road tire
    model, lets the wheels spin up)."""
    spec = importlib.util.spec_from_file_location(
        "seed002_traction_compare",
        Path(__file__).resolve().parents[1] / "experiments" / "seed002_traction_compare.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--smoke", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    for f in ("compare.json", "slip_traces.png", "torque_traces.png", "kpis.png"):
        assert (tmp_path / f).exists()
    t = json.loads((tmp_path / "compare.json").read_text())["table"]
    for rows in t.values():
        for k in rows.values():
            assert not k["nonfinite"]
    low = t["low_mu"]
    assert low["src"]["slip_rms_vs_target"] < 0.5 * low["none"]["slip_rms_vs_target"]
    assert low["src"]["distance_m"] > low["none"]["distance_m"]
    # the controller's own slip-min mode in `simulate` runs the same stages as the traction
    # loop's slip-min variant (cap = T_max there): the same trajectory up to float rounding
    # (measured: equal to the printed 3 decimals on both scenarios)
    for sn in ("low_mu", "split_mu"):
        for main, loop in (("main_lp", "none"), ("main_slipmin", "slipmin")):
            for kpi in ("distance_m", "speed_m_s", "heading_peak_deg"):
                assert abs(t[sn][main][kpi] - t[sn][loop][kpi]) < 1e-2, (sn, main, kpi)


def test_bad_parameters_raise():
    from tvsjax._errors import UserError
    from tvsjax.traction import MTTEParams

    with pytest.raises(UserError, match="eps"):
        SpeedEstimatorParams.per22(eps=0.0)
    with pytest.raises(UserError, match="alpha"):
        MTTEParams(alpha=jnp.asarray(0.0), tau_lpf=jnp.asarray(0.02), t_floor=jnp.asarray(4.0))
