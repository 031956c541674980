"""Entry-point helpers (`tvsjax.cli.xla`): XLA's CPU code-generation defaults and CPU devices."""

from __future__ import annotations

import os

import jaxlib
import pytest

from tvsjax.cli import xla as P

FLAG = P.XLA_CPU_DEFAULTS[0]


@pytest.fixture
def env(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv(P.XLA_ENV, raising=False)
    monkeypatch.setattr(jaxlib, "__version__", "0.10.2")
    return monkeypatch


def test_flags_added_once_and_kept_with_the_callers(env):
    env.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert P.apply_xla_cpu_defaults() == P.XLA_CPU_DEFAULTS
    assert os.environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FLAG}"
    assert P.apply_xla_cpu_defaults() == ()  # already there: not added twice
    assert os.environ["XLA_FLAGS"].count(FLAG.split("=")[0]) == 1


def test_callers_own_value_wins(env):
    env.setenv("XLA_FLAGS", FLAG.split("=")[0] + "=true")
    assert P.apply_xla_cpu_defaults() == ()


@pytest.mark.parametrize("off", ["0", "off", "false"])
def test_switched_off_by_the_environment(env, off):
    env.setenv(P.XLA_ENV, off)
    assert P.apply_xla_cpu_defaults() == ()


@pytest.mark.parametrize("version", ["0.9.1", "0.11.0", "1.0.0", "dev"])
def test_other_jaxlib_versions_get_no_flags(env, version):
    # XLA aborts the process on a flag it does not know: only the measured version gets them
    env.setattr(jaxlib, "__version__", version)
    assert P.apply_xla_cpu_defaults() == ()


# --- CPU devices (`apply_cpu_devices`) -------------------------------------------------------


@pytest.fixture
def dev_env(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv(P.CPU_DEVICES_ENV, raising=False)
    return monkeypatch


def test_one_device_per_usable_core_by_default(dev_env):
    dev_env.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert P.cpu_device_count() == 3
    assert P.apply_cpu_devices() == 3
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    dev_env.setattr(os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    assert P.cpu_device_count() == P.MAX_CPU_DEVICES


def test_usable_cores_follows_the_affinity_mask_else_the_cpu_count(monkeypatch):
    from tvsjax._host import usable_cores

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {2, 5}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert usable_cores() == 2  # the mask (taskset, a container's CPU set), not the machine's 8
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # a platform without it
    assert usable_cores() == 8
    monkeypatch.setattr(os, "cpu_count", lambda: None)  # "undeterminable" (os.cpu_count docs)
    assert usable_cores() == 1


def test_device_count_from_the_environment_and_the_callers_flag_wins(dev_env):
    dev_env.setenv(P.CPU_DEVICES_ENV, "1")
    assert P.apply_cpu_devices() == 1
    assert "XLA_FLAGS" not in os.environ  # one device: XLA's default, nothing added
    dev_env.setenv(P.CPU_DEVICES_ENV, "4")
    dev_env.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert P.apply_cpu_devices() == 2
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"


@pytest.mark.parametrize("bad", ["0", "-2", "two", "1.5"])
def test_bad_device_count_is_refused_by_name(dev_env, bad):
    dev_env.setenv(P.CPU_DEVICES_ENV, bad)
    with pytest.raises(ValueError, match=P.CPU_DEVICES_ENV):
        P.apply_cpu_devices()
