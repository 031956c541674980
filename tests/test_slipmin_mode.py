"""Slip-minimisation as an allocator mode of the main closed loop (issue 15, item 1):
`ControllerParams.allocation_mode = "slipmin"` in `simulate`, the TOML `[controller]` setting,
the export of the setting, and the exact slip-min callback used by `Allocation.EXACT`."""

from __future__ import annotations

import dataclasses
import json
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import allocator as al
from tvsjax import config as C
from tvsjax import export
from tvsjax import manoeuvres as M
from tvsjax import simulate as S
from tvsjax._errors import UserError
from tvsjax.allocation import slipmin as sm
from tvsjax.allocation.cases import random_inputs
from tvsjax.controller import ALLOCATION_MODES, ControllerParams

DURATION = 1.2


@pytest.fixture(scope="module")
def turn_runs():
    """A 10 m/s constant-velocity turn (steering ramped to 30° over 0.2-0.6 s), PER's LP and
    slip-min allocation, the same car, controller gains, driver and demand."""
    man = M.constant_velocity_turn(speed=10.0, steer_deg=30.0, t_ramp=0.2, ramp_time=0.4,
                                   duration=DURATION)
    sc = S.Scenario.default(man)
    cfg = S.SimConfig(duration=DURATION)
    out = {}
    for mode in ALLOCATION_MODES:
        s = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller,
                                                                   allocation_mode=mode))
        out[mode] = S.simulate_batch(S.stack_scenarios([s]), cfg)
    return out


def test_default_mode_is_pers_lp():
    assert ControllerParams.per22().allocation_mode == "lp"
    with pytest.raises(ValueError, match="allocation_mode must be one of"):
        ControllerParams.per22(allocation_mode="minmax")


def test_slipmin_closed_loop_is_finite_and_tracks_the_demand(turn_runs):
    """Slip-min gets the same yaw target and bounds and the pedal's force demand: the driver
    holds the target speed (10 m/s) and the yaw rate follows r_ref as with PER's LP.

    Tolerances: speed within 0.1 m/s of the LP run (the driver's speed loop closes around
    either allocation; measured 9.888 vs 9.935 m/s) and 0.3 m/s of the target, the yaw-rate
    tracking error (RMS of r_ref − r after the steering ramp) within 10 % + 0.005 rad/s of
    the LP's (measured 0.085 vs 0.093 rad/s), and no FAILED or INVALID step."""
    lp, smr = turn_runs["lp"], turn_runs["slipmin"]
    for r in (lp, smr):
        assert all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(r.trace))
    st = np.asarray(smr.trace.alloc_status[0])
    assert not np.any(st & (int(sm.SlipMinStatus.FAILED) | int(sm.SlipMinStatus.INVALID_INPUT)))
    assert not int(smr.status[0]) & int(S.Status.INFEASIBLE | S.Status.SPUN_OUT)
    v_lp, v_sm = float(lp.trace.vx[0, -1]), float(smr.trace.vx[0, -1])
    assert abs(v_sm - v_lp) < 0.1
    assert abs(v_sm - 10.0) < 0.3
    t = np.asarray(lp.trace.t[0])
    late = t > 0.6

    def rms(r):
        e = np.asarray(r.trace.r_ref[0] - r.trace.r[0])[late]
        return float(np.sqrt(np.mean(e ** 2)))

    print(f"speed lp {v_lp:.4f} slipmin {v_sm:.4f}; yaw rms lp {rms(lp):.5f} "
          f"slipmin {rms(smr):.5f}")
    assert rms(smr) <= 1.1 * rms(lp) + 0.005
    # the torques differ from the LP's: slip-min is really in the loop
    assert float(np.max(np.abs(np.asarray(smr.trace.torque - lp.trace.torque)))) > 0.1


def test_exact_callback_matches_the_host_solver():
    """`slipmin_exact_callback` (inside jit, vmapped) solves the same QP as the host reference
    `solve_slipmin_exact`: identical DAQP solves of identical float32-formed data."""
    n = 16
    inp, _ = random_inputs(n, 3)
    rng = np.random.default_rng(4)
    base = jax.vmap(lambda kw: al.build_problem(**kw))(
        {k: jnp.asarray(v, jnp.float32) for k, v in inp.items()})
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    probs = jax.vmap(lambda b, f, m, z: sm.build_slipmin_problem(b, force=f, mu=m, fz=z))(
        base, f32(rng.uniform(-1500, 3500, n)), f32(rng.uniform(0.3, 1.6, (n, 4))),
        f32(rng.uniform(0.0, 1400.0, (n, 4))))
    cb = jax.jit(jax.vmap(sm.slipmin_exact_callback))(probs)
    ref = sm.solve_slipmin_exact(probs)
    assert ref["found"].all() and bool(np.all(np.asarray(cb.valid)))
    np.testing.assert_allclose(np.asarray(cb.torque), ref["torque"], atol=1e-4)


def test_force_range_is_the_lp_optimum():
    """`slipmin.force_range` (closed form) against scipy's LP: max/min Σ C T over the box and
    the power interval, on random TVS_SPEC 7 problems (consistent bounds, feasible power).
    Tolerance 1e-3 relative: float32 data and the closed form's float32 arithmetic."""
    from scipy.optimize import linprog

    inp, _ = random_inputs(60, 8)
    base = jax.vmap(lambda kw: al.build_problem(**kw))(
        {k: jnp.asarray(v, jnp.float32) for k, v in inp.items()})
    rng_ = np.asarray(jax.jit(jax.vmap(sm.force_range))(base))
    checked = 0
    for k in range(60):
        b = jax.tree.map(lambda x, k=k: np.asarray(x[k], np.float64), base)
        if np.any(b.lb > b.ub):
            continue
        bounds = list(zip(b.lb, b.ub, strict=True))
        A = np.stack([b.p_coef, -b.p_coef])
        h = np.asarray([b.p_hi, -b.p_lo])
        hi = linprog(-b.c_t2f, A_ub=A, b_ub=h, bounds=bounds)
        lo = linprog(b.c_t2f, A_ub=A, b_ub=h, bounds=bounds)
        if not (hi.success and lo.success):
            continue
        scale = float(np.sum(np.abs(b.c_t2f) * np.maximum(np.abs(b.lb), np.abs(b.ub))))
        assert abs(rng_[k, 1] + hi.fun) <= 1e-3 * scale
        assert abs(rng_[k, 0] - lo.fun) <= 1e-3 * scale
        checked += 1
    assert checked >= 20


STEP = '[[scenario]]\nkind = "step_steer"\nspeed = 10.0\nduration = 2.0\n'


def test_toml_setting_round_trip(tmp_path):
    cfg = C.parse_config(tomllib.loads("[controller]\nallocation_mode = 'slipmin'\n" + STEP))
    assert cfg.controller["allocation_mode"] == "slipmin"
    path = tmp_path / "job.toml"
    path.write_text(C.dump_config(cfg))
    back = C.load_config(path)
    assert back == cfg
    job = C.build_job(back)
    assert job.scenarios.controller.allocation_mode == "slipmin"
    assert C.build_job(C.parse_config(tomllib.loads(STEP))).scenarios.controller.allocation_mode \
        == "lp"


@pytest.mark.parametrize("text, needle", [
    ("[controller]\nallocation_mode = 'qp'\n" + STEP,
     "controller.allocation_mode = 'qp': choose one of lp, slipmin"),
    (STEP + "controller.allocation_mode = 'slipmin'\n",
     "controller.allocation_mode: a static setting"),
])
def test_toml_bad_setting_names_the_key(text, needle):
    with pytest.raises(UserError, match=needle.replace("(", r"\(").replace(".", r"\.")):
        C.parse_config(tomllib.loads(text))


def test_export_carries_the_setting(tmp_path):
    cp = dataclasses.replace(export.float64_controller(), allocation_mode="slipmin")
    prov = {"package_version": "0", "git_commit": None}
    doc = tomllib.loads(export.to_toml(cp, prov))
    assert doc["settings"] == {"allocation_mode": "slipmin", "power_row": "per22",
                               "power_speed": "measured", "yaw_form": "table"}
    assert export.controller_from_export(doc).allocation_mode == "slipmin"
    assert export.controller_from_export(json.loads(export.to_json(cp, prov))
                                         ).allocation_mode == "slipmin"
    line = "controller settings (static, no startup.m names): allocation_mode = slipmin"
    assert line in export.to_matlab(cp, prov) and line in export.to_c_header(cp, prov)
    # the MATLAB and C readers still read the values back exactly
    assert export.read_matlab(export.to_matlab(cp, prov)) == export.per_values(cp)
    bad = dict(doc, settings={"allocation_mode": "max"})
    with pytest.raises(UserError, match="allocation_mode = 'max': choose one of lp, slipmin"):
        export.controller_from_export(bad)
    # a tuning run's static settings (result.json `controller_static`) reach the export
    table = export.controller_table(export.float64_controller())
    result = {"format": "tvsjax-tune-result", "version": 1, "finished": True,
              "controller": table, "provenance": prov, "objective": {}, "verdict": {},
              "controller_static": {"allocation_mode": "slipmin", "power_row": "per22",
                                    "yaw_form": "table", "period": 0.015}}
    run = tmp_path / "run"
    run.mkdir()
    (run / "result.json").write_text(json.dumps(result))
    (path,) = export.export_run(run, "json")
    assert json.loads(path.read_text())["settings"]["allocation_mode"] == "slipmin"
