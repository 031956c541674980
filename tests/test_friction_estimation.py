"""The seed-003 friction estimator: RLS on constructed linear systems, forgetting, gates,
classification, bad logs, the CLI and the reproduction experiment's smoke size.

Constructed signals: with η = 1, no aero and no drive yaw moment, the normalised force
difference of eq 18 is y = μ_f − μ_r = k²·ṙ·L/(g·l_f·l_r) (a_y cancels), and eq 20 gives
φ = δ − L·r/v. Choosing φ_k and θ*_k, setting ṙ_k = θ*_k·φ_k·g·l_f·l_r/(k²L), integrating r
with the same backward difference the estimator uses and δ_k = φ_k + L·r_k/v makes
y_k = θ*_k·φ_k exactly. The reference for RLS is the closed form of exponentially weighted least
squares with a prior: θ_n = (λⁿθ₀/p₀ + Σλ^(n−k)φ_k y_k)/(λⁿ/p₀ + Σλ^(n−k)φ_k²).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tvsjax import cli
from tvsjax._errors import UserError
from tvsjax.estimation import friction as fr
from tvsjax.estimation import friction_logs as fl

LF, LR, K2, G, V, DT = 1.2, 1.4, 1.5, 9.81, 20.0, 0.01
L = LF + LR
EST = jax.jit(fr.estimate)  # parameters as arguments: one compile per shape, not per value


def _params(lam=1.0, **kw):
    base = dict(lf=LF, lr=LR, k2=K2, c0_dry=10.0, mu_dry=100.0, g=G, lambda_min=lam,
                lambda_max=lam, phi_min=1e-9, v_min=1.0, p0=1e8, p_max=1e12, theta0=3.0,
                absolute=False)  # fmt: skip
    base.update(kw)
    return fr.FrictionEstimatorParams.for_car(**base)


def synth(theta, phi, ay=None):
    """Signals (t, ay, r, vx, delta) whose regression data are exactly y_k = theta_k·phi_k."""
    theta, phi = np.asarray(theta, float), np.asarray(phi, float)
    n = phi.size
    rdot = theta * phi * G * LF * LR / (K2 * L)
    rdot[0] = 0.0
    r = np.cumsum(rdot * DT)
    delta = phi + L * r / V
    t = DT * np.arange(n)
    ay = 0.3 * np.sin(np.arange(n) / 7.0) if ay is None else ay
    return t, ay, r, np.full(n, V), delta


def closed_form(lam, theta0, p0, phi, y):
    """Exponentially weighted LS with prior, over updates k = 1..n−1 (sample 0 primes)."""
    phi, y = phi[1:], y[1:]
    n = phi.size
    w = lam ** np.arange(n - 1, -1, -1, dtype=float)
    num = lam**n * theta0 / p0 + np.sum(w * phi * y)
    den = lam**n / p0 + np.sum(w * phi * phi)
    return num / den


N = 400
PHI = 0.01 + 0.005 * np.sin(2 * np.pi * np.arange(N) / 50.0)  # never small: every gate open


@pytest.mark.parametrize("lam", [1.0, 0.97])
def test_rls_recovers_exact_parameter(x64, lam):
    theta_star = 7.3
    p = _params(lam)
    _, out = EST(p, *synth(np.full(N, theta_star), PHI))
    assert np.all(np.asarray(out.gate[1:]) == 1.0) and out.gate[0] == 0.0
    # exact up to the prior's weight (θ₀ − θ*)/(1 + p₀Σφ²) ≈ 1e-6 with p₀ = 1e8
    np.testing.assert_allclose(out.c0[-1], theta_star, rtol=5e-7)
    np.testing.assert_allclose(out.y[1:], theta_star * PHI[1:], rtol=1e-9)
    np.testing.assert_allclose(out.phi, PHI, rtol=1e-9)
    np.testing.assert_allclose(out.c0[-1], closed_form(lam, 3.0, 1e8, PHI, theta_star * PHI),
                               rtol=1e-10)  # fmt: skip


def test_forgetting_tracks_a_jump_as_specified(x64):
    """θ* jumps from 9 to 2.5: the estimate equals the exponentially weighted LS closed form at
    every λ; with λ = 1 it is the plain LS mixture, with λ < 1 it follows the new value."""
    theta = np.where(np.arange(N) < N // 2, 9.0, 2.5)
    y = theta * PHI
    finals = {}
    for lam in (1.0, 0.97, 0.9):
        _, out = EST(_params(lam), *synth(theta, PHI))
        for k in (N // 2 + 10, N - 1):
            np.testing.assert_allclose(out.c0[k], closed_form(lam, 3.0, 1e8, PHI[: k + 1],
                                                              y[: k + 1]), rtol=1e-9)  # fmt: skip
        finals[lam] = float(out.c0[-1])
    assert abs(finals[1.0] - 5.75) < 0.3  # about the mean of 9 and 2.5
    assert abs(finals[0.97] - 2.5) < 0.03 and abs(finals[0.9] - 2.5) < 1e-7  # ~λ^200


def test_forgetting_factor_follows_the_steering_rate(x64):
    """λ(δ̇) = λ_max − (λ_max − λ_min)·min(|δ̇|/δ̇_ref, 1) (module docstring)."""
    p = _params(lambda_min=0.9, lambda_max=0.99, rate_ref=0.5)
    rates = np.repeat([0.0, 0.25, -0.5, 1.0], 5)
    delta = np.cumsum(rates * DT)
    n = delta.size
    _, out = EST(p, DT * np.arange(n), np.zeros(n), np.zeros(n), np.full(n, V), delta)
    expect = 0.99 - 0.09 * np.minimum(np.abs(rates), 0.5) / 0.5
    np.testing.assert_allclose(out.lam[1:], expect[1:], rtol=1e-12)


def test_no_update_and_no_forgetting_without_excitation(x64):
    """A straight stretch (φ = 0) holds θ and P exactly, with the SMALL_EXCITATION flag."""
    p = _params(0.9, phi_min=1e-3)
    phi = np.concatenate([PHI[:100], np.zeros(100), PHI[:100]])
    _, out = EST(p, *synth(np.full(phi.size, 4.0), phi))
    seg = slice(101, 200)
    assert np.all(np.asarray(out.gate[seg]) == 0.0)
    assert np.all(np.asarray(out.c0[seg]) == float(out.c0[100]))
    assert np.all(np.asarray(out.p[seg]) == float(out.p[100]))
    assert np.all((np.asarray(out.status[seg]) & fr.Status.SMALL_EXCITATION) != 0)
    np.testing.assert_allclose(out.c0[-1], 4.0, rtol=1e-9)


def test_absolute_regression_and_batching(x64):
    """The seed's |y| = C₀|φ| form on sign-changing data; vmap over a batch of θ*."""
    phi = 0.01 * np.sin(2 * np.pi * np.arange(N) / 50.0)
    p = _params(0.98, absolute=True, phi_min=1e-4)
    sig = [synth(np.full(N, th), phi) for th in (2.0, 11.0)]
    stacked = [jnp.asarray(np.stack(a)) for a in zip(*sig, strict=True)]
    _, out = jax.vmap(lambda *s: EST(p, *s))(*stacked)
    np.testing.assert_allclose(out.c0[:, -1], [2.0, 11.0], rtol=1e-7)  # prior weight


def test_classification_with_hysteresis(x64):
    p = _params()  # classes ice, packed_snow, dry at 10 × (0.12, 0.21, 1.0)
    assert p.class_names == ("ice", "packed_snow", "dry")
    b_hi = np.sqrt(2.1 * 10.0)  # 4.583
    c = lambda v, cur: int(fr.classify(p, v, cur))  # noqa: E731
    assert c(4.3, -1) == 1 and c(4.3, 2) == 2  # inside the band below the boundary: stays dry
    assert c(0.95 * b_hi / 1.1, 2) == 1  # beyond b·(1 − h): switches
    assert c(1.05 * b_hi, 1) == 1 and c(1.11 * b_hi, 1) == 2
    assert c(0.5, 2) == 0 and c(50.0, 0) == 2


def test_bad_signals_never_nan(x64):
    """Zero speed, no excitation and NaN samples: finite outputs, explicit status, finite
    gradients with respect to every parameter leaf."""
    p = fr.FrictionEstimatorParams.for_car(lf=LF, lr=LR, k2=K2, c0_dry=10.0, mu_dry=1.0)
    n = 60
    t = DT * np.arange(n)
    wig = np.sin(np.arange(n) / 3.0)
    cases = {
        "standstill": (t, 0.5 * wig, 0.2 * wig, np.zeros(n), 0.05 * wig),
        "straight": (t, np.zeros(n), np.zeros(n), np.full(n, V), np.zeros(n)),
        "nan": (t, np.where(np.arange(n) % 7 == 3, np.nan, 0.2 * wig), 0.01 * wig,
                np.full(n, V), 0.002 * wig),
    }  # fmt: skip

    @eqx.filter_jit
    @eqx.filter_grad
    def grad(q, sig):
        _, o = fr.estimate(q, *sig)
        return jnp.sum(o.c0) + jnp.sum(o.mu_scale) + jnp.sum(o.gate)

    for name, sig in cases.items():
        _, out = EST(p, *sig)
        for leaf in jax.tree.leaves(out):
            assert np.all(np.isfinite(np.asarray(leaf))), name
        s = fr.summarise(p, out)
        st = np.asarray(out.status)
        if name == "standstill":
            assert np.all(st & fr.Status.LOW_SPEED) and np.all(st & fr.Status.NOT_EXCITED)
            assert s["class"] == "not enough excitation" and s["mu_est_final"] == 1.0
            assert float(out.c0[-1]) == 10.0
        if name == "straight":
            assert np.all(st & fr.Status.SMALL_EXCITATION)
            assert s["class"] == "not enough excitation" and not s["valid"]
        if name == "nan":
            assert np.all((st[3::7] & fr.Status.BAD_SAMPLE) != 0)
        grads = grad(p, tuple(jnp.asarray(a) for a in sig))
        for leaf in jax.tree.leaves(grads):
            assert np.all(np.isfinite(np.asarray(leaf))), name


def test_parameters_are_tunable_by_optax(x64):
    """The tracking error after a jump is differentiable in the forgetting bounds and one Adam
    step on them lowers it (the estimator's parameters are optax-tunable leaves)."""
    theta = np.where(np.arange(N) < N // 2, 9.0, 2.5)
    sig = synth(theta, PHI)
    p = _params(0.995, lambda_min=0.9, rate_ref=1.0)

    def loss(q):
        _, o = EST(q, *sig)
        return jnp.mean(jnp.square(o.c0[N // 2 :] - 2.5))

    tun, rest = eqx.partition(p, lambda x: eqx.is_inexact_array(x))
    only = jax.tree.map(lambda _: False, tun)
    only = eqx.tree_at(lambda q: (q.lambda_min, q.lambda_max), only, (True, True))
    tun, fixed = eqx.partition(tun, only)
    opt = optax.adam(1e-3)
    state = opt.init(tun)
    f = lambda tn: loss(eqx.combine(tn, fixed, rest))  # noqa: E731
    l0, g = jax.value_and_grad(f)(tun)
    assert np.isfinite(g.lambda_max) and g.lambda_max > 0  # less memory tracks the jump faster
    upd, state = opt.update(g, state)
    assert f(optax.apply_updates(tun, upd)) < l0


def test_drive_yaw_moment_is_removed(x64):
    """A torque-vectoring yaw moment M_x/m enters eq 18 with the opposite sign of k²ṙ: the
    estimate on data with ṙ from M_x alone and mz_long = M_x/m is unchanged."""
    t, ay, r, vx, delta = synth(np.full(N, 6.0), PHI)
    p = _params(0.98)
    extra = 0.4 * np.ones(N)  # M_x/m [m²/s²] adds extra/k² to ṙ
    r2 = r + np.cumsum(np.r_[0.0, extra[1:]] / K2 * DT)
    delta2 = delta + L * (r2 - r) / V
    _, a = EST(p, t, ay, r, vx, delta)
    # the slip difference must stay that of the lateral forces: only ṙ changes, φ as before
    _, b = EST(p, t, ay, r2, vx, delta2, mz_long=extra)
    np.testing.assert_allclose(b.y[1:], a.y[1:], atol=1e-9)  # sample 0 only primes ṙ
    np.testing.assert_allclose(b.c0, a.c0, rtol=1e-9)


# --- logs and the CLI -------------------------------------------------------------------------


def _csv(path, cols: dict):
    names = list(cols)
    np.savetxt(path, np.column_stack([cols[n] for n in names]), delimiter=",",
               header=",".join(names), comments="")  # fmt: skip


def test_bad_logs_give_clear_messages(tmp_path):
    t, ay, r, vx, delta = synth(np.full(20, 5.0), PHI[:20])
    _csv(tmp_path / "a.csv", dict(t=t, ay=ay, r=r, delta=delta))
    with pytest.raises(UserError, match=r"missing channel\(s\) \['vx'\]"):
        fl.load_log(tmp_path / "a.csv")
    _csv(tmp_path / "b.csv", dict(t=t, ay=ay, r=r, vx=vx))
    with pytest.raises(UserError, match="delta \\(or steer_wheel\\)"):
        fl.load_log(tmp_path / "b.csv")
    t2 = t.copy()
    t2[5] = t2[4]
    _csv(tmp_path / "c.csv", dict(t=t2, ay=ay, r=r, vx=vx, delta=delta))
    with pytest.raises(UserError, match="strictly increasing; row 6"):
        fl.load_log(tmp_path / "c.csv")
    (tmp_path / "run").mkdir()
    with pytest.raises(UserError, match="no timeseries"):
        fl.find_logs(tmp_path / "run")
    with pytest.raises(UserError, match="not found|no such"):
        fl.find_logs(tmp_path / "nope.csv")


def test_cli_estimate_friction(tmp_path, capsys):
    """On a PER22 log built to have C₀ = 9 (packed snow × PER22's dry C₀ ≈ 43) the CLI says
    packed snow; on a straight log it says 'not enough excitation'; outputs are complete."""
    from tvsjax import dynamics

    est = fr.FrictionEstimatorParams.from_plant(dynamics.PlantParams.per22())
    geo = dynamics.PlantParams.per22().geometry
    lf, lr, k2 = float(geo.lf), float(geo.lr), float(est.k2)
    n, v, th = 300, 15.0, 9.0
    phi = 4e-3 * np.sin(2 * np.pi * np.arange(n) / 60.0)
    g_eff = G + float(est.aero) * v**2  # PER22's downforce enters the normalisation (eq 18)
    rdot = th * phi * g_eff * lf * lr / (k2 * (lf + lr))
    rdot[0] = 0
    r = np.cumsum(rdot * 0.015)
    delta = phi + (lf + lr) * r / v
    t = 0.015 * np.arange(n)
    run = tmp_path / "run"
    (run / "timeseries").mkdir(parents=True)
    _csv(run / "timeseries" / "snow.csv", dict(t=t, x=v * t, ay=np.zeros(n), r=r,
                                                 vx=np.full(n, v), delta=delta))  # fmt: skip
    _csv(
        run / "timeseries" / "straight.csv",
        dict(t=t, ay=np.zeros(n), r=np.zeros(n), vx=np.full(n, v), steer_wheel=np.zeros(n)),
    )  # noqa: E501
    out = tmp_path / "est"
    assert cli.main(["estimate-friction", str(run), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "snow: packed_snow" in printed and "straight: not enough excitation" in printed
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"]["snow"]["class"] == "packed_snow"
    assert abs(s["runs"]["snow"]["c0_final"] - th) < 1e-3 * th  # float32 CLI
    assert s["runs"]["straight"]["status_counts"]["NOT_EXCITED"] == n
    for name in ("snow", "straight"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
        head = (out / "estimate" / f"{name}.csv").read_text().splitlines()[0]
        assert head.startswith("t,c0,p,lam,gate")
    # an existing output is refused without --force; a missing channel is a clear error
    assert cli.main(["estimate-friction", str(run), "--out", str(out)]) == 2
    _csv(tmp_path / "bad.csv", dict(t=t, ay=np.zeros(n), vx=np.full(n, v), delta=delta))
    assert cli.main(["estimate-friction", str(tmp_path / "bad.csv"), "--out",
                     str(tmp_path / "e2")]) == 2  # fmt: skip
    assert "missing channel(s) ['r']" in capsys.readouterr().err
    assert not (tmp_path / "e2").exists()


# --- experiments (smoke sizes) ----------------------------------------------------------------

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_seed003_reproduce_smoke(tmp_path, capsys):
    assert _load("seed003_reproduce").main(["--smoke", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert {r["surface"] for r in s["results"]} == {"dry", "packed_snow"}
    for r in s["results"]:
        assert np.isfinite(r["c0_final"]) and r["c0_final"] > 0
    for f in ("c0_seed003.png", "scatter_seed003.png"):
        assert (tmp_path / f).read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_seed003_adaptive_tv_smoke(tmp_path, capsys):
    assert _load("seed003_adaptive_tv").main(["--smoke", "--out", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert [r["controller"] for r in s["results"]] == ["fixed dry", "adaptive class"]
    assert all(r["finite"] and not r["spun"] for r in s["results"])
    assert (tmp_path / "adaptive_tv.png").read_bytes()[:4] == b"\x89PNG"


def test_drive_yaw_moment_from_logged_torques():
    """Straight wheels (delta = 0, no toe): x_i = (s_f, −s_f, s_r, −s_r), C_T2F = (29, 29, 35,
    35) 1/m, m = 296 kg (TVS_SPEC 1, 7), so
    M_x/m = (29·s_f·(T_fl − T_fr) + 35·s_r·(T_rl − T_rr))/296."""
    from tvsjax.controller import ControllerParams

    n = 3
    tq = {"torque_fl": np.full(n, 10.0), "torque_fr": np.full(n, 4.0),
          "torque_rl": np.full(n, 20.0), "torque_rr": np.full(n, -5.0)}  # fmt: skip
    log = dict(t=np.arange(n) * 0.015, delta=np.zeros(n), **tq)
    mz = fl.drive_yaw_moment(log, ControllerParams.per22())
    expect = (29 * 0.647895 * 6.0 + 35 * 0.62102 * 25.0) / 296.0
    np.testing.assert_allclose(mz, expect, rtol=1e-5)
    assert np.all(fl.drive_yaw_moment(log, None) == 0.0)  # no torque vectoring
    np.testing.assert_allclose(fl.drive_yaw_moment({**log, "mz_long": np.ones(n)}, None), 1.0)


def test_adapt_controller_scales_friction_beliefs():
    """The adaptive controller's yaw ceiling r_max(V) and slip-limit force F_xmax (at α = 0:
    μ_x·F_z·R(k_limit), TVS_SPEC 4) scale with the friction estimate; 1 changes nothing."""
    from tvsjax import controller as ctl
    from tvsjax import tire as tr
    from tvsjax.estimation import adaptive

    cp = ctl.ControllerParams.per22()
    low = adaptive.adapt_controller(cp, jnp.asarray(0.35))
    v = jnp.asarray([5.0, 15.0, 25.0])
    np.testing.assert_allclose(ctl.yaw_rate_limit(low, v), 0.35 * ctl.yaw_rate_limit(cp, v),
                               rtol=1e-6)  # fmt: skip
    f = lambda c: tr.fx_max(c.tire, 700.0, 0.0, c.k_limit)  # noqa: E731
    np.testing.assert_allclose(f(low), 0.35 * f(cp), rtol=1e-5)
    same = adaptive.adapt_controller(cp, jnp.asarray(1.0))
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(cp), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    rec = dict(t=np.arange(1, 5) * 0.5, x=np.array([0.0, 5.0, 11.0, 20.0]),
               beta=np.array([0.0, 0.1, -0.6, 0.0]), r=np.zeros(4),
               r_ref=np.full(4, 0.2))  # fmt: skip
    k = adaptive.kpis(rec, x_finish=10.0)
    assert bool(k["spun"]) and float(k["time"]) == 1.5
    np.testing.assert_allclose([k["beta_peak"], k["yaw_rms"]], [0.6, 0.2], rtol=1e-6)
