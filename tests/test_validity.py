"""Per-scenario input validation under jit: `Status.INVALID_INPUT`, NaN-marked KPIs, the other
scenarios untouched (issue 12). The batch shape (8 scenarios) and `SimConfig(duration=3.0)` are
those of tests/test_standstill.py and tests/test_fuzz.py, so one pytest run compiles the closed
loop once for all three.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import manoeuvres as man
from tvsjax import params, validity
from tvsjax import simulate as sim

DUR = 3.0

# (lane, parameter, bad value, expected validity bits)
BROKEN = [
    (1, "plant.mass", -300.0, validity.OUT_OF_RANGE),  # the case: ran with status OK
    # the NaN gain gave FALLBACK only, with finite KPIs
    (3, "controller.p_gain", np.nan, validity.NONFINITE_GAIN | validity.NONFINITE),
    (4, "controller.i_gain", np.inf, validity.NONFINITE_GAIN | validity.NONFINITE),
    (6, "plant.tire.lambda_mux", 0.0, validity.OUT_OF_RANGE),
]


def _good():
    ms = [man.step_steer(v, steer_deg=s, t_step=0.5, duration=DUR)
          for v in (6.0, 12.0) for s in (-60.0, -20.0, 20.0, 60.0)]
    return [sim.Scenario.default(m) for m in ms]


def _set(sc, name, value):
    # a jax array skips params.set's eager finiteness check: this is the library path that a
    # traced or hand-edited batch takes, which only the in-jit check can catch
    return params.set(sc, name, jnp.asarray(value, dtype=jnp.float32))


@pytest.fixture(scope="module")
def runs():
    good = _good()
    bad = list(good)
    for lane, name, value, _ in BROKEN:
        bad[lane] = _set(bad[lane], name, value)
    cfg = sim.SimConfig(duration=DUR)
    out = [sim.simulate_batch(sim.stack_scenarios(x), cfg) for x in (good, bad)]
    return [jax.tree.map(np.asarray, r) for r in out], bad


def test_invalid_scenarios_are_flagged_and_nan_marked(runs):
    (good, bad), _ = runs
    broken = {lane for lane, *_ in BROKEN}
    for i in range(8):
        flagged = bool(bad.status[i] & sim.Status.INVALID_INPUT)
        assert flagged == (i in broken), i
        for k, v in bad.kpis.items():
            assert np.isnan(v[i]) == (i in broken), (i, k)
    assert not np.any(good.status & sim.Status.INVALID_INPUT)


def test_other_scenarios_are_untouched(runs):
    (good, bad), _ = runs
    for i in {0, 2, 5, 7}:
        assert bad.status[i] == good.status[i]
        for k in good.kpis:
            np.testing.assert_array_equal(bad.kpis[k][i], good.kpis[k][i], err_msg=k)
        np.testing.assert_array_equal(bad.trace.r[i], good.trace.r[i])
        np.testing.assert_array_equal(bad.trace.torque[i], good.trace.torque[i])


def test_codes_name_the_problem(runs):
    _, bad = runs
    codes = np.asarray(jax.jit(jax.vmap(validity.invalid_code))(sim.stack_scenarios(bad)))
    expect = np.zeros(8, dtype=int)
    for lane, _, _, bits in BROKEN:
        expect[lane] = bits
    np.testing.assert_array_equal(codes, expect)
    assert validity.explain(codes[3]) == ["NONFINITE_GAIN", "NONFINITE"]
    msgs = validity.violations(bad[1])
    assert msgs == ["plant.mass = -300.0: outside (0, inf)"]
    assert validity.violations(bad[3]) == ["controller.p_gain = nan: not finite"]
    assert validity.violations(_good()[0]) == []


def test_nan_elsewhere_is_nonfinite_not_gain():
    sc = _good()[0]
    sc = eqx.tree_at(lambda s: s.manoeuvre.v0, sc, jnp.asarray(jnp.nan))
    assert int(validity.invalid_code(sc)) == validity.NONFINITE
    sc = _set(_good()[0], "controller.yaw_rmax[2]", np.nan)
    assert int(validity.invalid_code(sc)) == validity.NONFINITE_GAIN | validity.NONFINITE
