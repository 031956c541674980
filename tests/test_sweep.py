"""Sweeps: designs, eager validation, resumable chunked runs, backends, autodiff sensitivities.

Tiny manoeuvres (0.6 s step steer) and few points; one compiled chunk function is shared by
the tests through a module fixture. The sharded run is a subprocess with two forced CPU
devices; the Ray run starts a local 2-CPU Ray instance (skipped without Ray).
"""

from __future__ import annotations

import copy
import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from tvsjax import sweep
from tvsjax._errors import UserError
from tvsjax._progress import CACHE_ENV, cache_switched_off
from tvsjax.cli import main
from tvsjax.rundir import RunDirExists

KPIS = ["yaw_rms", "ay_peak", "beta_peak", "energy"]


def _doc(design="sobol", n=8, chunk=4, **sweep_kw):
    doc = {
        "sweep": {"design": design, "seed": 3, "chunk": chunk, "kpis": list(KPIS), **sweep_kw},
        "parameter": [
            {"name": "plant.mu_road", "min": 0.5, "max": 1.0},
            {"name": "controller.p_gain", "min": 5.0, "max": 60.0, "unit": "1/s", "scale": "log"},
        ],
        "simulation": {"duration": 0.6},
        "scenario": [
            {"kind": "step_steer", "speed": 12.0, "steer_deg": 40.0, "t_step": 0.1, "duration": 0.6}
        ],
    }
    if design != "grid":
        doc["sweep"]["n"] = n
    else:
        doc["parameter"][0]["points"] = 3
        doc["parameter"][1]["points"] = 2
    return doc


def _equal_tables(a, b):
    assert list(a) == list(b)
    for k in a:
        if a[k].dtype == object:
            assert list(a[k]) == list(b[k]), k
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def spec():
    return sweep.parse_spec(_doc(), source="test")


@pytest.fixture(scope="module")
def runner(spec):
    r = sweep.ChunkRunner.from_spec(spec)
    r.compile()
    return r


def test_runner_skips_the_patch_coverage_only_where_no_patch_can_be_in_use(spec, runner):
    # the job's surface has no patch and mu_road/p_gain cannot make one: coverage off (the same
    # values, simulate.patches_off_if_unused); a swept patch box or edge keeps it on
    from tvsjax import config

    assert config.build_job(spec.job).sim_config.surface_patches is True  # the job's setting
    assert runner.sim_config.surface_patches is False
    doc = _doc()
    doc["parameter"].append({"name": "plant.surface.edge", "min": 0.1, "max": 1.0})
    moved = sweep.ChunkRunner.from_spec(sweep.parse_spec(doc, source="test"))
    assert moved.sim_config.surface_patches is True
    from tvsjax.sweep.runner import moves_patches

    assert moves_patches(["plant.mass", "plant.surface.patch_box[0]"])
    assert not moves_patches(["plant.mass", "plant.surface.patch_mu[0]", "controller.p_gain"])


@pytest.fixture(scope="module")
def reference(spec, runner, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "sweep"
    return sweep.run_sweep(spec, out, backend=sweep.LocalBackend(runner=runner), progress=False)


# --- designs -------------------------------------------------------------------------------------


@pytest.mark.parametrize("design", ["random", "lhs", "sobol"])
def test_design_bounds_counts_and_seed(design):
    d = _doc(design, n=64)
    spec = sweep.parse_spec(d)
    v = sweep.design_values(spec)
    assert v.shape == (64, 2)
    assert np.all((v[:, 0] >= 0.5) & (v[:, 0] <= 1.0))
    assert np.all((v[:, 1] >= 5.0) & (v[:, 1] <= 60.0))
    np.testing.assert_array_equal(v, sweep.design_values(spec))  # deterministic
    d["sweep"]["seed"] = 4
    assert not np.allclose(v, sweep.design_values(sweep.parse_spec(d)))
    if design in ("lhs", "sobol"):  # stratified: one point in each of n bins per dimension
        u = sweep.design_unit(spec)
        for j in range(2):
            counts = np.bincount(np.floor(u[:, j] * 64).astype(int), minlength=64)
            np.testing.assert_array_equal(counts, np.ones(64))


def test_sobol_balance_in_two_dimensions():
    # a scrambled Sobol' net of 2^m points: each elementary 2-D box of volume 1/n holds one
    u = sweep.design_unit(sweep.parse_spec(_doc("sobol", n=16)))
    for bx, by in [(4, 4), (2, 8), (8, 2)]:
        ix = np.floor(u[:, 0] * bx).astype(int)
        iy = np.floor(u[:, 1] * by).astype(int)
        np.testing.assert_array_equal(np.bincount(ix * by + iy, minlength=16), np.ones(16))


def test_grid_full_factorial_and_log_scale():
    spec = sweep.parse_spec(_doc("grid"))
    assert spec.n == 6
    v = sweep.design_values(spec)
    np.testing.assert_allclose(v[:, 0], np.repeat([0.5, 0.75, 1.0], 2))  # first slowest
    np.testing.assert_allclose(v[:, 1], np.tile([5.0, 60.0], 3))
    u = np.linspace(0, 1, 5)
    p = sweep.Parameter("controller.p_gain", 5.0, 60.0, scale="log")
    np.testing.assert_allclose(np.diff(np.log(p.from_unit(u))), np.log(12) / 4)


# --- bad input -----------------------------------------------------------------------------------


def _bad(edit):
    d = copy.deepcopy(_doc())
    edit(d)
    return d


BAD = [
    (lambda d: d["parameter"][0].update(name="plant.hcg"), r"parameter\[0\].name.*no 'hcg'"),
    (lambda d: d["parameter"][0].update(name="car.mass"), r"plant\.' here"),
    (lambda d: d["parameter"][0].update(min=1.0), r"parameter\[0\].*empty range"),
    (lambda d: d["parameter"][0].update(min=2.0), r"parameter\[0\].*inverted range"),
    (lambda d: d["parameter"][1].update(min=-1.0), r"log scale needs min > 0"),
    (lambda d: d["parameter"][1].update(unit="rad/s"), r"parameter\[1\].unit.*'1/s'"),
    (
        lambda d: d["parameter"].append({"name": "plant.mass", "min": -5.0, "max": 300.0}),
        r"parameter\[2\].min.*plant.mass",
    ),
    (
        lambda d: d["parameter"].append({"name": "controller.yaw_rmax", "min": 1, "max": 2}),
        r"shape \(10,\)",
    ),
    (lambda d: d["sweep"].update(n=12), r"sweep.n = 12: a Sobol design needs a power of 2"),
    (lambda d: d["sweep"].update(n=2**17, chunk=1), r"sweep.chunk = 1: 131072 points make"),
    (lambda d: d["sweep"].update(kpis=["yaw"]), r"unknown KPI 'yaw'"),
    (lambda d: d["sweep"].update(design="halton"), r"sweep.design = 'halton'"),
    (lambda d: d["scenario"][0].update(speed=[10.0, 12.0]), r"exactly one base run"),
    (lambda d: d["parameter"][0].update(points=3), r"points: only for design 'grid'"),
    (lambda d: d.update(parameter=[]), r"no parameters"),
]


@pytest.mark.parametrize(("edit", "match"), BAD)
def test_bad_spec_fails_before_simulation(edit, match, monkeypatch):
    import tvsjax.simulate

    def boom(*a, **k):
        raise AssertionError("simulated although the spec is invalid")

    monkeypatch.setattr(tvsjax.simulate, "simulate", boom)
    monkeypatch.setattr(sweep.ChunkRunner, "__init__", boom)
    with pytest.raises(UserError, match=match):
        sweep.parse_spec(_bad(edit))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_ray_address_fails_before_simulation(spec, tmp_path, monkeypatch):
    monkeypatch.setattr(sweep.ChunkRunner, "__init__", lambda *a, **k: 1 / 0)
    addr = f"127.0.0.1:{_free_port()}"
    with pytest.raises(UserError, match=r"cannot reach the Ray head|needs Ray"):
        sweep.run_sweep(spec, tmp_path / "out", backend=sweep.RayBackend(address=addr))
    assert not (tmp_path / "out").exists()
    spec_file = tmp_path / "s.toml"
    import tomli_w

    spec_file.write_text(tomli_w.dumps(_doc()))
    rc = main(
        [
            "sweep",
            str(spec_file),
            "--backend",
            "ray",
            "--ray-address",
            addr,
            "--out",
            str(tmp_path / "cli"),
        ]
    )
    assert rc == 2 and not (tmp_path / "cli").exists()
    with pytest.raises(UserError, match="expected HOST:PORT"):
        sweep.check_ray_address("nonsense")


# --- running -------------------------------------------------------------------------------------


def test_table_contents(spec, reference):
    t = reference.table
    assert list(t) == sweep.columns(spec)
    np.testing.assert_array_equal(t["index"], np.arange(8))
    np.testing.assert_array_equal(t["plant.mu_road"], sweep.design_values(spec)[:, 0])
    assert np.all(np.isfinite(t["yaw_rms"])) and np.all(t["energy"] > 0)
    assert all(
        f == sweep.status_flags(s) for f, s in zip(t["status_flags"], t["status"], strict=True)
    )
    # more friction: more lateral acceleration at the same steering input
    assert np.corrcoef(t["plant.mu_road"], t["ay_peak"])[0, 1] > 0.5
    out = reference.out
    assert (out / reference.summary["table"]).exists() and (out / "spec.toml").exists()
    assert (out / "figures" / "yaw_rms_vs_parameters.png").stat().st_size > 1000
    man = json.loads((out / "manifest.json").read_text())
    assert man["spec_hash"] == spec.hash and man["finished_chunks"] == [0, 1]


def test_resume_after_kill_gives_the_same_table(spec, runner, reference, tmp_path):
    out = tmp_path / "sweep"
    be = sweep.LocalBackend(runner=runner)

    class Killed(BaseException):
        pass

    def kill(cid):
        raise Killed

    with pytest.raises(Killed):
        sweep.run_sweep(spec, out, backend=be, progress=False, after_chunk=kill)
    assert sorted(p.name for p in (out / "parts").iterdir())[0].startswith("part-00000")
    assert not (out / "results.parquet").exists() and not (out / "results.csv").exists()
    (out / "parts" / ".part-00001.csv.x.tmp").write_text("half-written")  # a torn write
    with pytest.raises(RunDirExists, match="already holds this sweep") as exc:
        sweep.run_sweep(spec, out, backend=be, progress=False)
    assert exc.value.resumable  # the command line offers --resume (test_cli_sweep_resume_hint)
    other = _doc()
    other["sweep"]["seed"] = 99
    with pytest.raises(UserError, match="different sweep"):
        sweep.run_sweep(sweep.parse_spec(other), out, backend=be, progress=False, resume=True)
    res = sweep.run_sweep(spec, out, backend=be, progress=False, resume=True, figures=False)
    assert res.summary["timing"]["points_this_session"] == 4  # only chunk 1 was simulated
    _equal_tables(res.table, reference.table)
    _equal_tables(sweep.read_table(res.table_path), reference.table)


def test_resume_recomputes_a_damaged_part(spec, runner, reference, tmp_path, capsys):
    """A part file whose bytes no longer match the manifest's checksum (a garbled number, a row
    cut short) is computed again on resume, and the final table is still the reference."""
    out = tmp_path / "sweep"
    be = sweep.LocalBackend(runner=runner)
    first = sweep.run_sweep(spec, out, backend=be, progress=False, figures=False)
    fmt = first.summary["table"].rsplit(".", 1)[1]
    part0 = out / "parts" / f"part-00000.{fmt}"
    part1 = out / "parts" / f"part-00001.{fmt}"
    if fmt == "csv":
        text = part0.read_text()
        part0.write_text(text.replace(".", "x", 1))  # a garbled number
        part1.write_text("\n".join(part1.read_text().splitlines()[:-1])[:-3])  # cut mid-row
    else:
        part0.write_bytes(part0.read_bytes()[:-20])
        part1.write_bytes(b"garbage")
    res = sweep.run_sweep(spec, out, backend=be, progress=False, resume=True, figures=False)
    assert sorted(res.summary["timing"]["recomputed_parts"]) == [
        f"parts/part-00000.{fmt}", f"parts/part-00001.{fmt}"
    ]
    assert res.summary["timing"]["points_this_session"] == 8
    assert "is damaged" in capsys.readouterr().err
    _equal_tables(res.table, reference.table)


def test_csv_and_parquet_tables_agree(runner, reference, tmp_path):
    spec_csv = sweep.parse_spec(_doc(format="csv"))
    res = sweep.run_sweep(
        spec_csv,
        tmp_path / "csv",
        backend=sweep.LocalBackend(runner=runner),
        progress=False,
        figures=False,
    )
    assert res.table_path.name == "results.csv"
    _equal_tables(sweep.read_table(res.table_path), reference.table)


def test_two_parameter_grid_heatmaps(runner, tmp_path):
    spec = sweep.parse_spec(_doc("grid"))  # same parameters and chunk: the same compiled fn
    res = sweep.run_sweep(
        spec, tmp_path / "g", backend=sweep.LocalBackend(runner=runner), progress=False
    )
    assert len(res.table["index"]) == 6
    assert (tmp_path / "g" / "figures" / "heatmap_ay_peak.png").stat().st_size > 1000


SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax
    from tvsjax import sweep
    from tvsjax._progress import enable_compilation_cache
    enable_compilation_cache()  # this test process's cache (tests/conftest.py), as the CLI's
    assert len(jax.devices()) == 2, jax.devices()
    spec = sweep.parse_spec(json.loads(sys.argv[1]))
    res = {}
    for label, devs in (("one", jax.devices()[:1]), ("sharded", jax.devices())):
        r = sweep.run_sweep(spec, f"{sys.argv[2]}/{label}", figures=False, progress=False,
                            backend=sweep.LocalBackend(devices=devs))
        res[label] = {k: v.tolist() for k, v in r.table.items()}
    print("RESULT" + json.dumps(res))
    """
)


class _FakeLowered:
    """A stand-in for `jax.stages.Lowered`: `compile()` waits for `after` (an Event, if given),
    sets `started`, sleeps, records (name, thread), then returns or raises."""

    def __init__(self, name, log, delay=0.0, fail=False, after=None):
        self.name, self.log, self.delay, self.fail, self.after = name, log, delay, fail, after
        self.started = threading.Event()

    def compile(self):
        import time

        if self.after is not None:
            assert self.after.wait(timeout=10)
        self.started.set()
        time.sleep(self.delay)
        self.log.append((self.name, threading.current_thread().name))
        if self.fail:
            raise RuntimeError(f"{self.name} failed")
        return f"compiled {self.name}"


def test_compile_all_keeps_the_order_and_waits_for_every_compile(monkeypatch):
    from tvsjax.sweep import runner

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    log = []
    b = _FakeLowered("b", log)
    # "a" runs only once "b" has started (one after the other, "a" would wait in vain)
    assert runner.compile_all([_FakeLowered("a", log, 0.2, after=b.started), b]) == [
        "compiled a", "compiled b"]
    assert [n for n, _ in log] == ["b", "a"]  # both ran at once: "b" finished first
    assert all(t.startswith("tvsjax-compile") for _, t in log)
    # a failure is raised only after the compile still running has finished (none is left
    # running in a thread): "b" starts and takes 0.3 s, "a" fails as soon as "b" has started
    log.clear()
    b = _FakeLowered("b", log, 0.3)
    with pytest.raises(RuntimeError, match="a failed"):
        runner.compile_all([_FakeLowered("a", log, fail=True, after=b.started), b])
    assert [n for n, _ in log] == ["a", "b"]
    # one core: one after the other, in this thread
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    log.clear()
    assert runner.compile_all([_FakeLowered("a", log), _FakeLowered("b", log)]) == [
        "compiled a", "compiled b"]
    assert [t for _, t in log] == [threading.current_thread().name] * 2


def test_sharded_equals_unsharded_in_subprocess(reference, tmp_path):
    # Two host devices in a subprocess; the chunks are split over them (one chunk per device,
    # the same single-device program on each), so the table is bit-identical to the
    # single-device table of this process (ChunkRunner docstring: why not a partitioned one).
    # the caller's XLA flags are kept (conftest adds the CLI's code-generation default): the
    # subprocess must compile with the same flags as this process for bit-identical tables.
    # With the suite's two devices they are this process's flags exactly, so the subprocess
    # loads the single-device program `runner` compiled from this process's compilation cache
    # (JAX's cache key hashes XLA_FLAGS: a second copy of the device flag would miss it)
    device_flag = "--xla_force_host_platform_device_count"
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(device_flag)]
    env = dict(os.environ, XLA_FLAGS=" ".join([*flags, f"{device_flag}=2"]), JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED, json.dumps(_doc(format="csv")), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    ref = {k: np.asarray(v) for k, v in reference.table.items()}
    for label in ("one", "sharded"):
        _equal_tables({k: np.asarray(v) for k, v in out[label].items()}, ref)


def test_ray_backend_equals_local(spec, reference, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray not installed (pip install 'tvsjax[ray]')")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fork warnings from JAX, Ray's own deprecations
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        # the actors use this test process's compilation cache (tests/conftest.py), so they
        # load the chunk program that `runner` compiled instead of compiling it twice more;
        # the same program either way (XLA compiles deterministically), only not its compile
        cache = os.environ.get(CACHE_ENV, "")
        if cache_switched_off(cache):  # the caller switched the cache off
            cache = str(tmp_path / "jax_cache")
        be = sweep.RayBackend(workers=2, num_cpus=1, cache_dir=cache)
        res = sweep.run_sweep(spec, tmp_path / "ray", backend=be, progress=False, figures=False)
        assert ray.is_initialized()  # the backend leaves a Ray it did not start running
    finally:
        ray.shutdown()
    _equal_tables(res.table, reference.table)
    assert res.summary["backend"]["backend"] == "ray"
    assert res.summary["backend"]["cluster_resources"]["CPU"] == 2


def test_cli_sweep_example_check_and_run(tmp_path, capsys):
    ex = tmp_path / "example.toml"
    assert main(["sweep", "--example", "--out", str(ex)]) == 0
    assert main(["sweep", str(ex), "--check"]) == 0
    assert "plant.h_cg: [0.25, 0.35] m linear" in capsys.readouterr().out
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_cli_names_the_flags_for_an_existing_sweep(reference, tmp_path, capsys):
    """The library raises RunDirExists (resumable); the command line turns it into a message
    naming --resume and --force, before anything is compiled."""
    import tomli_w

    spec_file = tmp_path / "s.toml"
    spec_file.write_text(tomli_w.dumps(_doc()))
    before = sorted(p.name for p in reference.out.iterdir())
    rc = main(["sweep", str(spec_file), "--out", str(reference.out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume" in err and "--force" in err and "Traceback" not in err
    assert sorted(p.name for p in reference.out.iterdir()) == before
    rc = main(["sweep", str(spec_file), "--out", str(tmp_path / "none"), "--resume"])
    err = capsys.readouterr().err
    assert rc == 2 and "nothing to resume" in err and not (tmp_path / "none").exists()


# --- autodiff sensitivities ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def sens64(tmp_path_factory):
    with jax.enable_x64(True):
        d = _doc()
        d["simulation"]["x64"] = True
        d["parameter"].append({"name": "plant.h_cg", "min": 0.25, "max": 0.35})
        spec = sweep.parse_spec(d)
        sens = sweep.spec_sensitivities(spec, at="center")
        out = tmp_path_factory.mktemp("sens")
        files = sweep.write_sensitivities(sens, out)
        return spec, sens, out, files


def test_jacobian_matches_central_differences(sens64):
    spec, sens, _, _ = sens64
    assert sens.mode == "jacfwd"  # 3 parameters <= 4 KPIs
    p0 = sens.values
    h = 1e-5 * np.abs(p0)
    rows = []
    for j in range(len(p0)):
        for s in (1, -1):
            rows.append(p0 + s * h[j] * np.eye(len(p0))[j])
    with jax.enable_x64(True):
        r = sweep.ChunkRunner.from_spec(spec)
        r.size = len(rows)
        kp, st = r.run(np.asarray(rows))
    assert np.all(st == sens.status)
    fd = np.stack([(kp[2 * j] - kp[2 * j + 1]) / (2 * h[j]) for j in range(len(p0))], axis=1)
    scale = np.max(np.abs(fd), axis=1, keepdims=True)
    np.testing.assert_allclose(sens.jacobian / scale, fd / scale, atol=2e-4)
    np.testing.assert_allclose(
        sens.elasticity, sens.jacobian * p0 / sens.kpi_values[:, None], rtol=1e-12
    )


def test_sensitivity_outputs(sens64):
    _, sens, out, files = sens64
    doc = json.loads((out / "sensitivities.json").read_text())
    ranked = [r for r in doc["ranked"] if r["kpi"] == "ay_peak"]
    assert [r["rank"] for r in ranked] == [1, 2, 3]
    el = [abs(r["elasticity"]) for r in ranked]
    assert el == sorted(el, reverse=True)
    assert ranked[0]["parameter"] == "plant.mu_road"  # friction dominates the peak a_y
    assert (out / "figures" / "tornado_ay_peak.png").stat().st_size > 1000
    assert (out / "sensitivities.csv").read_text().startswith("kpi,kpi_unit,rank,parameter")
    assert sweep.jacobian_mode(3, 16) == "jacfwd" and sweep.jacobian_mode(5, 2) == "jacrev"


def test_elasticity_guard_at_zero_kpi():
    s = sweep.Sensitivities(
        names=["a"],
        kpis=["yaw_rms"],
        values=np.array([2.0]),
        kpi_values=np.array([0.0]),
        jacobian=np.array([[1.0]]),
        elasticity=np.array([[np.nan]]),
        mode="jacfwd",
        status=0,
        kpi_tol=1e-6,
    )
    assert s.ranked()[0]["elasticity"] is None


@pytest.mark.slow
def test_jacrev_equals_jacfwd(sens64):
    spec, sens, _, _ = sens64
    with jax.enable_x64(True):
        rev = sweep.spec_sensitivities(spec, at="center", mode="jacrev")
    np.testing.assert_allclose(rev.jacobian, sens.jacobian, rtol=1e-8, atol=1e-12)


def test_bench_sweep_smoke(tmp_path):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "bench_sweep.py"
    mod_spec = importlib.util.spec_from_file_location("bench_sweep", path)
    mod = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(mod)
    report = mod.main(["--smoke", "--backends", "local", "--out", str(tmp_path)])
    local = report["results"]["local"]
    assert local["scenarios_per_s"] > 0 and local["compile_s"] > 0
    assert json.loads((tmp_path / "bench_sweep.json").read_text())["n"] == 8
