"""The `track` manoeuvre (a closed circuit from a centre-line file or the built-in lap) and the
`path_time` KPI (issue 10: performance along a closed path)."""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import circuits, config, driver, kpis
from tvsjax import manoeuvres as man
from tvsjax._errors import UserError


def _circle_file(tmp_path, radius=20.0, n=64, header=True):
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    lines = ["x_m, y_m"] if header else []
    lines += ["# a circle", ""]
    lines += [f"{radius * math.sin(p):.6f}, {radius * (1 - math.cos(p)):.6f}" for p in phi]
    path = tmp_path / "circle.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_track_from_a_file_starts_at_the_origin_heading_x_and_has_the_lap_length(tmp_path):
    path = _circle_file(tmp_path, radius=20.0)
    m = man.track(speed=10.0, centreline=str(path), laps=2.0)
    px, py, ps = (np.asarray(a) for a in (m.path_x, m.path_y, m.path_s))
    start = int(np.argmin(np.hypot(px, py)))
    assert abs(px[start]) < 1e-6 and abs(py[start]) < 1e-6
    assert abs(py[start + 1] - py[start]) < 0.05 * (px[start + 1] - px[start])  # heading +x
    # two laps of a 64-gon inscribed in R = 20 m: perimeter 2·64·R·sin(π/64) (closed form),
    # resampled at equal arc length (the chords of the resampling shorten it slightly)
    perimeter = 2 * 64 * 20.0 * math.sin(math.pi / 64)
    assert ps[-1] - ps[start] == pytest.approx(2 * perimeter, rel=2e-3)
    assert float(m.duration) == pytest.approx(1.25 * 2 * perimeter / 10.0, rel=2e-3)
    assert float(m.path_w) == 1.0


def test_builtin_circuit_is_an_autocross_like_lap():
    x, y = circuits.builtin_circuit()
    seg = np.hypot(np.diff(np.append(x, x[0])), np.diff(np.append(y, y[0])))
    assert 250.0 < seg.sum() < 300.0
    m = man.track(speed=11.0)
    assert float(m.path_s[-1]) > 250.0


@pytest.mark.parametrize(
    "content, match",
    [
        ("x,y\n0,0\n1,1\n", "at least 8"),
        ("x,y\n" + "".join(f"{i},0\n" for i in range(7)) + "a,b\n", "line 9"),
        ("x,y\n" + "".join(f"{0.001 * i},{0.001 * i * i}\n" for i in range(10)), "at least 20 m"),
    ],
)
def test_bad_centrelines_are_clear_errors(tmp_path, content, match):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(UserError, match=match):
        man.track(centreline=str(p))
    with pytest.raises(UserError, match="no such file"):
        man.track(centreline=str(tmp_path / "missing.csv"))


def test_track_from_toml_takes_the_centreline_string(tmp_path):
    path = _circle_file(tmp_path)
    doc = config.default_document()
    doc["scenario"] = [{"kind": "track", "speed": 9.0, "centreline": str(path), "laps": 1.0}]
    doc["simulation"] = {"duration": 18.0}
    cfg = config.parse_config(doc)
    assert cfg.runs[0].args["centreline"] == str(path)
    bad = {**doc, "scenario": [{"kind": "track", "centreline": 3.0}]}
    with pytest.raises(UserError, match="centreline: expected a string"):
        config.parse_config(bad)


def test_path_time_is_the_time_to_cover_the_path():
    # A constructed run that drives along the path at a constant 10 m/s: path_time is the
    # path length ahead of the start divided by the speed (closed form); path_error counts
    # only until then (afterwards the car leaves the path: the driver has nothing to follow).
    m = man.track(speed=10.0, laps=1.0)
    ahead = float(m.path_s[-1]) - float(m.path_s[int(np.argmin(np.hypot(m.path_x, m.path_y)))])
    t = np.arange(0.0, 1.2 * ahead / 10.0, 0.015)
    dist = 10.0 * t
    s_path = np.asarray(m.path_s) - float(m.path_s[8])
    x = np.interp(dist, s_path, np.asarray(m.path_x))
    y = np.interp(dist, s_path, np.asarray(m.path_y))
    beyond = dist > s_path[-1]
    y = np.where(beyond, y + (dist - s_path[-1]), y)  # leave the path after its end
    n = t.shape[0]
    z1, z4 = np.zeros(n), np.zeros((n, 4))
    fields = {f.name: z4 if f.name in ("torque", "lb", "ub", "fz", "fx", "fy", "alpha", "slip",
                                        "utilisation") else z1
              for f in dataclasses.fields(kpis.Trace)}
    fields.update(t=t, x=x, y=y, distance=dist, vx=np.full(n, 10.0), target_speed=np.full(n, 10.0))
    fields = {k: (jnp.asarray(v) if v is not None else None) for k, v in fields.items()}
    tr = kpis.Trace(**fields)
    out = kpis.tracking(tr, m, jnp.asarray(t[-1]))
    assert float(out["path_time"]) == pytest.approx(ahead / 10.0, rel=1e-3)
    assert float(out["path_error"]) < 0.1


def test_pure_pursuit_nearest_point_is_argmins():
    """The driver's nearest path point (`driver._pure_pursuit`, a min-reduction and the first
    index reaching it) is the one `jnp.argmin` picks over the window: the first of equal
    minima, the first NaN where a distance is NaN, index 0 where the window is empty."""
    m = man.skidpad(11.0, duration=2.0)
    # a tie: path point i + 1 moved to the mirror image of point i about a pose 1 cm from it,
    # so the two squared distances are the same float; the first one must win
    i = 150
    x_t, y_t = float(m.path_x[i]) + 0.01, float(m.path_y[i])
    m = eqx.tree_at(lambda q: (q.path_x, q.path_y), m, (
        m.path_x.at[i + 1].set(2 * x_t - m.path_x[i]), m.path_y.at[i + 1].set(y_t)))
    dp, s = driver.DriverParams.default(), np.asarray(m.path_s)
    nearest = jax.jit(lambda ds, x, y: driver._pure_pursuit(dp, ds, m, x, y, 0.0, 10.0)[1])
    d2 = jnp.square(m.path_x - x_t) + jnp.square(m.path_y - y_t)
    assert d2[i] == d2[i + 1] == jnp.min(d2)
    rng = np.random.default_rng(0)
    cases = [(float(s[i]), x_t, y_t)]
    cases += [(float(rng.uniform(0, s[-1])), float(rng.uniform(-30, 30)),
               float(rng.uniform(-5, 50))) for _ in range(20)]
    cases += [(1e4, 0.0, 0.0), (5.0, float("nan"), 0.0)]  # an empty window; a NaN position
    for s_prev, x, y in cases:
        ds = driver.DriverState(speed_integral=jnp.float32(0.0), path_s=jnp.float32(s_prev))
        d2 = jnp.square(m.path_x - x) + jnp.square(m.path_y - y)
        window = (m.path_s >= s_prev - 2.0) & (m.path_s <= s_prev + 10.0)
        ref = s[int(jnp.argmin(jnp.where(window, d2, jnp.inf)))]
        assert float(nearest(ds, jnp.float32(x), jnp.float32(y))) == ref, (s_prev, x, y)
