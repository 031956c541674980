"""Job files as TOML documents: reading (`load_document`, `load_config`), the commented
default job (`DEFAULT_TOML`), and writing the resolved form (`to_document`, `dump_config`)."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from typing import Any

from tvsjax._errors import UserError
from tvsjax.config.job import Config, parse_config


def load_config(path: str | os.PathLike) -> Config:
    """Read and validate a TOML job file (`UserError` for a missing file, bad TOML, bad keys)."""
    return parse_config(load_document(path), source=os.fspath(path))


def load_document(path: str | os.PathLike) -> dict[str, Any]:
    """The raw TOML document of a job file (for editing before `parse_config`)."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise UserError(
            f"{path}: not a TOML file (not UTF-8 text: byte {exc.start} is 0x"
            f"{exc.object[exc.start]:02x}); give a job file written as text"
        ) from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read it ({exc.strerror})") from None


# --- the default job ----------------------------------------------------------------------------

DEFAULT_TOML = """\
# tvsjax simulation job: the PER22 car, controller and driver on a batch of manoeuvres.
# Run it with:   tvsjax simulate THIS_FILE.toml --out runs/NAME [--compare-baseline]
# Units are SI (m, s, kg, N, rad) except keys ending in _deg (degrees).

[simulation]
# duration = 20.0              # [s] simulated time; default: the longest manoeuvre
allocation = "differentiable"  # "differentiable" (TV) | "exact" (qpsolvers, slow) | "equal" (no TV)
delay = 0.0                    # [s] sensor-to-motor delay (PER's simulations used 0.022)
decimate = 1                   # keep every k-th 15 ms controller step in the time series
noise = [0.0, 0.0, 0.0, 0.0]   # sensor noise std: speed [m/s], yaw rate [rad/s],
                               #   wheel speed [rad/s], acceleration [m/s^2]
x64 = false                    # float64 (slower)
# device_chunk = 128           # scenarios vectorised together on a device: a larger slice
                               #   runs as a loop over chunks inside the compiled call; 0 = the
                               #   whole slice; default 128 on CPU devices, the slice on GPUs
# save_substeps = true         # gradients store each plant substep per period (5-20 % faster
                               #   at large batches, more memory; no effect on values);
                               #   default: on where batches run in chunks (CPU), else off

[car]           # plant overrides by name (tvsjax.dynamics.PlantParams), for example:
# mass = 296.0                 # [kg] including the driver
# mu_road = 0.6667             # road friction scale; one value or 4 (FL, FR, RL, RR)
# "tire.lambda_muy" = 1.0
# n_substeps = 6               # static: integrator substeps per 15 ms

[controller]    # overrides on tvsjax.controller.ControllerParams, for example:
# p_gain = 30.0                # [1/s]
# yaw_rmax = [1.34, 1.34, 1.34, 1.66, 1.14, 1.24, 0.754, 0.849, 0.85, 0.85]  # [rad/s] at yaw_v

[driver]        # overrides on tvsjax.driver.DriverParams (kp, ki, brake_pressure_max, ...)

# One [[scenario]] table per manoeuvre; kind is a key of tvsjax.manoeuvres.BUILDERS and the
# other keys are that builder's arguments. A list makes one run per value (cartesian product
# over all list-valued keys), named <name>_<key><value>. Per-scenario overrides: car.X,
# controller.X, driver.X.

[[scenario]]                   # PER's Simulink study: steering ramp at 3 s, 20 s
kind = "constant_velocity_turn"
name = "cvt"
speed = [9.0, 15.0, 21.0]      # [m/s]
steer_deg = 60.0               # steering-wheel angle [deg], > 0 right turn
t_ramp = 3.0                   # [s]
duration = 20.0                # [s]

[[scenario]]
kind = "step_steer"
name = "step_steer"
speed = 15.0
steer_deg = 45.0

[[scenario]]                   # FS skidpad centre line, 2 laps, path-following driver
kind = "skidpad"
name = "skidpad"
speed = 11.0

[[scenario]]                   # FS acceleration from rest, full pedal
kind = "acceleration"
name = "acceleration"

[[scenario]]
kind = "braking"
name = "braking"
speed = 20.0
# car.mu_road = 0.5            # e.g. a wet-road variant of this scenario only
"""
"""The default job (`tvsjax config show`), with comments."""


def default_document() -> dict[str, Any]:
    """The default job as a TOML document (dict)."""
    return tomllib.loads(DEFAULT_TOML)


def default_config() -> Config:
    """The default PER22 batch: constant-velocity turns at 9, 15 and 21 m/s, a step steer,
    the skidpad, acceleration and braking, with the TV controller."""
    return parse_config(default_document(), source="default config")


# --- writing ------------------------------------------------------------------------------------


def to_document(cfg: Config) -> dict[str, Any]:
    """The RESOLVED document of a `Config`: every run its own `[[scenario]]` table (products
    expanded, builder defaults and the duration filled in), so loading it reproduces `cfg`."""
    sim = dataclasses.asdict(cfg.simulation)
    sim["noise"] = list(sim["noise"])
    if sim["device_chunk"] is None:  # automatic (TOML has no null)
        del sim["device_chunk"]
    if sim["save_substeps"] is None:  # automatic, the default: documents (and job hashes) as
        del sim["save_substeps"]      # before the key existed
    doc: dict[str, Any] = {
        "simulation": sim,
        "car": dict(cfg.car),
        "controller": dict(cfg.controller),
        "driver": dict(cfg.driver),
    }
    scen = []
    for r in cfg.runs:
        t: dict[str, Any] = {"kind": r.kind, "name": r.name, "seed": r.seed, **r.args}
        for s in ("car", "controller", "driver"):
            if getattr(r, s):
                t[s] = dict(getattr(r, s))
        scen.append(t)
    doc["scenario"] = scen
    if cfg.ranges:
        doc["ranges"] = {k: list(v) for k, v in cfg.ranges.items()}
    return doc


def dump_config(cfg: Config, header: str | None = None) -> str:
    """The resolved configuration as TOML text (optional `header` comment lines first)."""
    import tomli_w

    text = tomli_w.dumps(to_document(cfg))
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + "\n" + text
    return text
