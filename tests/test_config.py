"""TOML simulation jobs: validation names the key, products expand, the resolved form round
trips, and `build_job` stacks the right values. No simulation runs here (nothing compiles)."""

from __future__ import annotations

import tomllib

import jax
import numpy as np
import pytest

from tvsjax import UserError
from tvsjax import config as C
from tvsjax.controller import Allocation

STEP = '[[scenario]]\nkind = "step_steer"\nspeed = 10.0\nduration = 2.0\n'


def _parse(text: str) -> C.Config:
    return C.parse_config(tomllib.loads(text), source="job.toml")


def test_default_config_is_the_per22_batch():
    cfg = C.default_config()
    assert cfg.names == [
        "cvt_speed9",
        "cvt_speed15",
        "cvt_speed21",
        "step_steer",
        "skidpad",
        "acceleration",
        "braking",
    ]
    assert cfg.simulation.duration == 20.0  # the longest manoeuvre (the 20 s turns)
    assert cfg.simulation.allocation == "differentiable"
    assert [r.seed for r in cfg.runs] == list(range(7))
    assert C.default_document() == tomllib.loads(C.DEFAULT_TOML)


def test_product_expansion_names_values_and_overrides():
    cfg = _parse(
        '[[scenario]]\nkind = "step_steer"\nname = "s"\nspeed = [10, 12.5]\n'
        "steer_deg = [-30, 30]\nseed = 7\ncar.mass = 310\n"
        '[[scenario]]\nkind = "skidpad"\nright = false\n'
    )
    assert cfg.names == [
        "s_speed10_steer_deg-30",
        "s_speed10_steer_deg30",
        "s_speed12.5_steer_deg-30",
        "s_speed12.5_steer_deg30",
        "skidpad_1",
    ]
    r = cfg.runs[2]
    assert r.args == {"speed": 12.5, "steer_deg": -30.0, "t_step": 1.0, "step_time": 0.15,
                      "duration": 5.0}  # fmt: skip
    assert r.car == {"mass": 310.0} and r.seed == 7
    assert cfg.runs[4].args["right"] is False and cfg.runs[4].seed == 4
    assert "duration" not in cfg.runs[4].args  # computed by the builder, not frozen
    assert cfg.runs[4].duration == pytest.approx(2 * np.pi * 9.125 * 2 / 11, rel=1e-6)


def test_round_trip_dump_load(tmp_path):
    text = (
        "[simulation]\nallocation = 'equal'\ndelay = 0.022\ndecimate = 2\n"
        "noise = [0.1, 0.01, 0.5, 0.2]\ndevice_chunk = 64\nsave_substeps = true\n"
        "[car]\nmass = 300\n'tire.lambda_mux' = 0.9\ntire.lambda_muy = 0.95\nn_substeps = 4\n"
        "mu_road = [0.6, 0.7, 0.6, 0.7]\n"
        "[controller]\np_gain = 20\n'yaw_rmax[3]' = 1.5\n[driver]\nkp = 0.5\n"
        "[[scenario]]\nkind = 'constant_velocity_turn'\nspeed = [6, 9]\nduration = 4\n"
        "t_ramp = 1\ncontroller.i_gain = 10\n"
        "[[scenario]]\nkind = 'skidpad'\nname = 'pad'\nright = false\n"
    )
    cfg = _parse(text)
    assert cfg.car == {"mass": 300.0, "tire.lambda_mux": 0.9, "tire.lambda_muy": 0.95,
                       "n_substeps": 4, "mu_road": [0.6, 0.7, 0.6, 0.7]}  # fmt: skip
    dumped = C.dump_config(cfg, header="a header\nsecond line")
    assert dumped.startswith("# a header\n# second line\n")
    assert cfg.simulation.device_chunk == 64 and C.build_job(cfg).sim_config.chunk == 64
    assert C.build_job(cfg).sim_config.save_substeps is True
    assert C.build_job(C.default_config()).sim_config.save_substeps is None  # automatic
    # the default is left out of resolved documents, so tune-job hashes of run directories
    # written before the key existed still match (tvsjax.tuning.spec.TuneSpec.hash); an
    # explicit false (the setting before it was automatic) is written out
    assert "save_substeps" not in C.to_document(C.default_config())["simulation"]
    off = _parse("[simulation]\nsave_substeps = false\n" + STEP)
    assert C.build_job(off).sim_config.save_substeps is False
    assert C.to_document(off)["simulation"]["save_substeps"] is False
    assert C.parse_config(tomllib.loads(C.dump_config(off))) == off
    path = tmp_path / "resolved.toml"
    path.write_text(dumped)
    back = C.load_config(path)
    assert back == cfg
    assert C.dump_config(back) == C.dump_config(cfg)
    assert C.parse_config(tomllib.loads(C.dump_config(C.default_config()))) == C.default_config()


BAD = [
    ("[foo]\n" + STEP, "[foo]: unknown section; allowed: simulation, car"),
    ("[simulation]\ndurationn = 3\n" + STEP, "simulation.durationn: unknown key; allowed: dur"),
    ("[simulation]\nallocation = 'qp'\n" + STEP, "simulation.allocation = 'qp': choose one of"),
    ("[simulation]\ndelay = -0.01\n" + STEP, "simulation.delay = -0.01 is outside"),
    ("[simulation]\ndecimate = 1.5\n" + STEP, "simulation.decimate: expected an integer"),
    ("[simulation]\nnoise = [1, 2]\n" + STEP, "simulation.noise: expected 4 standard dev"),
    ("[simulation]\nnoise = [0, 0, -1, 0]\n" + STEP, "simulation.noise[2] = -1 is outside"),
    ("[simulation]\nx64 = 'yes'\n" + STEP, "simulation.x64: expected true or false"),
    ("[simulation]\nsave_substeps = 1\n" + STEP, "simulation.save_substeps: expected true or f"),
    ("[simulation]\ndevice_chunk = -1\n" + STEP, "simulation.device_chunk = -1 must be >= 0"),
    ("[simulation]\ndevice_chunk = 1.5\n" + STEP, "simulation.device_chunk: expected an int"),
    ("[simulation]\nduration = 0\n" + STEP, "simulation.duration = 0 is outside"),
    ("[simulation]\nduration = 1\n" + STEP, "simulation.duration = 1 s is shorter than run"),
    ("[car]\nmass = -3\n" + STEP, "car.mass = -3.0 kg is outside the allowed range (0, inf) kg"),
    # the plausible range on the field (grams for kilograms), widened only explicitly
    ("[car]\nmass = 296000\n" + STEP, "car.mass = 296000.0 kg is outside the plausible range"),
    ("[ranges]\n'car.mass' = [5, 1]\n" + STEP, "ranges.car.mass = [5, 1]: LO must be below"),
    ("[ranges]\n'plant.mass' = [5, 10]\n" + STEP, "ranges.plant.mass: expected \"car.NAME\""),
    ("[car]\nmasss = 3\n" + STEP, "car.masss: unknown parameter 'masss'"),
    ("[car]\nmass = 'heavy'\n" + STEP, "car.mass: expected a number, got a string"),
    ("[car]\neta_gb = 1.5\n" + STEP, "car.eta_gb = 1.5 is outside the allowed range (0, 1]"),
    ("[car]\ntire.lambda_mux = 0\n" + STEP, "car.tire.lambda_mux = 0.0 is outside"),
    ("[car]\nmu_road = [1, 1]\n" + STEP, "car.mu_road: parameter 'mu_road' has shape (4,)"),
    ("[car]\nn_substeps = 0\n" + STEP, "car.n_substeps = 0 must be >= 1"),
    ("[car]\nintegrator = 'rk4'\n" + STEP, "car.integrator = 'rk4': choose one of"),
    ("[controller]\np_gain = -1\n" + STEP,
     "controller.p_gain = -1.0 1/s is outside the allowed range [0, inf) 1/s"),
    ("[controller]\n'yaw_v[2]' = 100\n" + STEP, "controller.yaw_v = [0.0, 3.0, 100.0"),
    ("[controller]\nperiod = 0\n" + STEP, "controller.period = 0 is outside"),
    ("[controller]\ncog_height = 0.3\n" + STEP,
     "controller.cog_height: 'controller.cog_height' is now 'controller.h_cg'"),
    ("[driver]\nki = -1\n" + STEP, "driver.ki = -1.0 1/m is outside the allowed range [0, inf)"),
    ("[simulation]\n", "scenario: no [[scenario]] tables"),
    ("[scenario]\nkind = 'skidpad'\n", "scenario: expected an array of tables"),
    ("[[scenario]]\nspeed = 3\n", "scenario[0].kind: missing"),
    ("[[scenario]]\nkind = 'step_sterr'\n", "scenario[0].kind = 'step_sterr': choose one"),
    ("[[scenario]]\nkind = 'step_steer'\n", "scenario[0].speed: required for kind 'step_st"),
    (STEP + "[[scenario]]\nkind = 'skidpad'\nsped = 3\n", "scenario[1].sped: unknown key"),
    (STEP * 2 + "[[scenario]]\nkind='braking'\nspeed=[10,50]\n", "scenario[2].speed[1] = 50"),
    (STEP + "[[scenario]]\nkind = 'braking'\nspeed = []\n", "scenario[1].speed: an empty"),
    ("[[scenario]]\nkind = 'skidpad'\nspeed = '11'\n", "scenario[0].speed: expected a number"),
    ("[[scenario]]\nkind = 'skidpad'\nright = 1\n", "scenario[0].right: expected true or false"),
    ("[[scenario]]\nkind = 'step_steer'\nspeed = 10\nt_step = 6\n", "scenario[0].t_step = 6"),
    ("[[scenario]]\nkind = 'skidpad'\nname = 'a/b'\n", "scenario[0].name = 'a/b': use"),
    ("[[scenario]]\nkind = 'skidpad'\nseed = -1\n", "scenario[0].seed = -1 must be >= 0"),
    ("[[scenario]]\nkind = 'skidpad'\ncar = 3\n", "scenario[0].car: expected a table"),
    ("[[scenario]]\nkind = 'skidpad'\ncar.n_substeps = 3\n", "scenario[0].car.n_substeps: a s"),
    (
        "[[scenario]]\nkind = 'skidpad'\ncontroller.p_gain = -2\n",
        "scenario[0].controller.p_gain = -2.0 1/s is outside",
    ),  # fmt: skip
    ("[[scenario]]\nkind = 'skidpad'\ndriver.kpp = 1\n", "scenario[0].driver.kpp: unknown par"),
    (
        "[[scenario]]\nkind='skidpad'\nname='x'\n[[scenario]]\nkind='braking'\nname='x'\n",
        "scenario[1].name: run name 'x' is also made by scenario[0]",
    ),  # fmt: skip
    ("[[scenario]]\nkind = 'split_mu_braking'\nmu_low = 3\n", "scenario[0].mu_low = 3 is out"),
    # the builder's own check, reported with the scenario and its arguments
    (
        "[[scenario]]\nkind = 'constant_steer_increasing_speed'\naccel = -1\n",
        "scenario[0] (constant_steer_increasing_speed: accel=-1): target speeds must be >= 0",
    ),  # fmt: skip
]


@pytest.mark.parametrize("text,needle", BAD, ids=[b[1][:40] for b in BAD])
def test_invalid_configs_name_the_key(text, needle):
    with pytest.raises(UserError) as info:
        _parse(text)
    msg = str(info.value)
    assert msg.startswith("job.toml: ")
    assert needle in msg, msg


def test_unknown_keys_list_the_allowed_ones():
    with pytest.raises(UserError, match="allowed: kind, name, seed, car, controller, driver, "
                       "speed, steer_deg, t_step, step_time, duration"):  # fmt: skip
        _parse("[[scenario]]\nkind = 'step_steer'\nspeed = 10\nsteer = 3\n")
    with pytest.raises(UserError, match=r"known: \['mass', 'h_cg'"):
        _parse("[car]\nmas = 1\n" + STEP)


def test_load_config_file_errors(tmp_path):
    with pytest.raises(UserError, match="nope.toml: file not found"):
        C.load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulation]\nduration = \n")
    with pytest.raises(UserError, match=r"bad.toml: not valid TOML: .*line 2"):
        C.load_config(bad)
    with pytest.raises(UserError, match="is a directory"):
        C.load_config(tmp_path)


def test_build_job_stacks_values_and_settings():
    cfg = _parse(
        "[simulation]\nallocation = 'equal'\ndelay = 0.022\ndecimate = 3\n"
        "[car]\nmu_road = 0.8\n[controller]\np_gain = 12\n"
        "[[scenario]]\nkind = 'step_steer'\nspeed = [8, 16]\nduration = 3\n"
        "[[scenario]]\nkind = 'braking'\ncar.mass = 320\ncontroller.p_gain = 5\n"
    )
    sim, names, sc = C.build_job(cfg)
    assert names == cfg.names and len(names) == 3
    assert sim.duration == 5.0 and sim.allocation is Allocation.EQUAL
    assert sim.delay == 0.022 and sim.decimate == 3
    np.testing.assert_allclose(sc.manoeuvre.v0, [8, 16, 20])
    np.testing.assert_allclose(sc.manoeuvre.duration, [3, 3, 5])
    np.testing.assert_allclose(sc.plant.mass, [296, 296, 320])
    np.testing.assert_allclose(sc.plant.mu_road, np.full((3, 4), 0.8), rtol=1e-6)
    np.testing.assert_allclose(sc.controller.p_gain, [12, 12, 5])
    assert sc.seed.dtype == np.uint32 and list(np.asarray(sc.seed)) == [0, 1, 2]
    assert sc.plant.mass.dtype == np.float32


def test_build_job_x64(x64):
    cfg = _parse("[simulation]\nx64 = true\n" + STEP)
    sc = C.build_job(cfg).scenarios
    assert cfg.simulation.x64 is True
    assert sc.plant.mass.dtype == np.float64 and sc.manoeuvre.steer_v.dtype == np.float64
    assert jax.config.jax_enable_x64


def test_widened_plausible_range_is_accepted_and_round_trips(tmp_path):
    """A value outside the field's plausible range (tvsjax.dynamics.PlantParams.mass:
    [100, 1000] kg) is accepted once the job widens that range, and the resolved config keeps
    the widening; the allowed range (mass > 0) still applies."""
    text = "[car]\nmass = 2000\n[ranges]\n'car.mass' = [50, 5000]\n" + STEP
    cfg = _parse(text)
    assert cfg.ranges == {"car.mass": (50.0, 5000.0)} and cfg.car == {"mass": 2000.0}
    f = tmp_path / "resolved.toml"
    f.write_text(C.dump_config(cfg))
    assert C.load_config(f) == cfg
    with pytest.raises(UserError, match="allowed range"):
        _parse("[car]\nmass = -1\n[ranges]\n'car.mass' = [-5, 5000]\n" + STEP)
