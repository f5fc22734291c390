"""A loop faster than the shipped sensors: a profile that inherits the shipped layout
with 1 ms sensor cycles, the virtual rig stepping on its profile's cycle, a real-time T_s
no shorter than the slowest sensor's cycle, a scenario's own [safety] keys, and a spin
that leaves the kernel's real-time budget alone."""

from __future__ import annotations

import math
import threading

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.profile import (
    DEFAULT_PROFILE,
    PROFILE_DIR,
    SENSOR_ROLES,
    ProfileError,
    RoleCodec,
    load_profile,
    shipped_profile,
)
from rigctl import bench, preflight
from rigctl.params import ConfigError, load_scenario
from rigctl.runtime.loop import DEFAULT_SPIN_S, MAX_SPIN_SHARE, spin_time_s
from virtual_rig.nodes import VirtualRig

from .cli_probe import rigctl, virtual_rig
from .conftest import CONFIG_DIR, SCENARIOS

pytestmark = pytest.mark.realtime

FAST = PROFILE_DIR / "hst_e2e_1ms.toml"
PAPER_1KHZ = SCENARIOS / "paper_1khz.toml"


def test_the_1_ms_profile_is_the_shipped_layout_with_faster_sensors():
    fast, shipped = load_profile(FAST), shipped_profile()
    assert fast.signals == shipped.signals and fast.dbc == shipped.dbc
    sensors = {fast.role(r).message for r in SENSOR_ROLES}
    assert fast.frames.keys() == shipped.frames.keys()
    for name, spec in fast.frames.items():
        mine = shipped.frames[name]
        assert (spec.crc, spec.counter) == (mine.crc, mine.counter)  # inherited, key by key
        assert spec.cycle_s == (0.001 if name in sensors else mine.cycle_s)
    assert fast.sensor_cycle_s == fast.slowest_sensor.cycle_s == 0.001
    assert shipped.sensor_cycle_s == shipped.slowest_sensor.cycle_s == 0.01


def test_a_base_is_read_relative_to_the_file_that_names_it(tmp_path):
    """The base's DBC is found next to the base, wherever the derived profile lies."""
    path = tmp_path / "mine.toml"
    path.write_text(f'[profile]\nbase = "{DEFAULT_PROFILE}"\n'
                    '[frames]\nDP_SENSOR = { cycle_s = 0.005 }\n')  # fmt: skip
    p = load_profile(path)
    assert p.dbc == shipped_profile().dbc and p.source == path
    assert p.frames["DP_SENSOR"].cycle_s == 0.005 and p.frames["DP_SENSOR"].crc == "DP_CRC"
    assert p.sensor_cycle_s == 0.005 and p.slowest_sensor.cycle_s == 0.01


@pytest.mark.parametrize(
    ("files", "problem"),
    [
        ({"a": f'[profile]\nbase = "{DEFAULT_PROFILE}"\n[frames]\nx = {{ cycle_s = 0.1 }}\n'},
         "a.toml:frames.x: 'x' is not a message of the DBC"),
        ({"a": f'frames = [1]\n[profile]\nbase = "{DEFAULT_PROFILE}"\n'},
         "a.toml:frames: expected a table"),
        ({"a": f'foo = 1\n[profile]\nbase = "{DEFAULT_PROFILE}"\n'},
         "a.toml:foo: unknown table (profile, signals, frames)"),
        ({"a": f'[profile]\nbase = "{DEFAULT_PROFILE}"\n[frames]\n'
               'DP_SENSOR = { cycle_s = 0.0 }\n'},
         "a.toml:frames.DP_SENSOR.cycle_s: the dp_pa sensor needs its cycle time"),
    ],
)  # fmt: skip
def test_a_bad_table_or_cycle_over_a_base_names_file_and_key(tmp_path, files, problem):
    """(The base chain itself: tests/test_toml_base.py.)"""
    for name, text in files.items():
        (tmp_path / f"{name}.toml").write_text(text)
    with pytest.raises(ProfileError) as err:
        load_profile(tmp_path / "a.toml")
    assert problem in str(err.value)


def test_the_1_khz_scenario_sets_its_own_stale_window():
    fast, paper = load_scenario(PAPER_1KHZ), load_scenario(SCENARIOS / "paper.toml")
    assert fast.t_s_s == 0.001 and fast.ticks == 60_000
    assert fast.safety.stale_ticks == 10 != paper.safety.stale_ticks
    assert {**vars(fast.safety), "stale_ticks": 0} == {**vars(paper.safety), "stale_ticks": 0}
    assert fast.controller == paper.controller and fast.model == paper.model


@pytest.mark.parametrize(
    ("safety", "problem"),
    [
        ("stale_tick = 3", "safety.stale_tick: unknown safety parameter"),
        ("stale_ticks = 11", "safety.stale_ticks: 11 is outside the allowed range"),
        ("arm_cycles = true", "safety.arm_cycles: expected an integer"),
        ("stale_ticks = 6", "safety.stale_ticks: 6 ticks of 0.1 s leave the rig unwatched"),
    ],
)
def test_a_scenarios_safety_keys_are_checked_at_the_scenario(tmp_path, safety, problem):
    path = tmp_path / "s.toml"
    path.write_text(f'[scenario]\nbase = "{SCENARIOS / "paper.toml"}"\nt_s_s = 0.1\n'
                    f'rig = "{CONFIG_DIR / "rig.toml"}"\n'
                    f'controller = "{CONFIG_DIR / "controller.toml"}"\n[safety]\n{safety}\n')  # fmt: skip
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert f"{path}:{problem}" in str(err.value)


@pytest.mark.parametrize("command", [rigctl, virtual_rig])
def test_a_tick_shorter_than_the_sensors_cycle_is_refused_before_the_bus(command):
    argv = ["--scenario", str(PAPER_1KHZ)]
    out = command(["run", *argv] if command is rigctl else argv)
    assert out.code == 2 and out.started_nothing, out.stderr
    assert (f"{PAPER_1KHZ}:scenario.t_s_s: 0.001 s is shorter than the 10 ms cycle of "
            f"DP_SENSOR in the profile {DEFAULT_PROFILE}") in out.stderr  # fmt: skip
    assert "hst_e2e_1ms.toml" in out.stderr


@given(t_s_s=st.floats(1e-3, 0.5), cycle_ms=st.integers(1, 100), lockstep=st.booleans())
def test_the_sensor_cycle_rule(t_s_s, cycle_ms, lockstep):
    """Refused exactly when real time would tick faster than a sensor sends."""
    codec = RoleCodec(load_profile(FAST))
    profile = codec.profile
    frames = {**profile.frames}
    for role in SENSOR_ROLES:
        name = profile.role(role).message
        frames[name] = frames[name].__class__(name, frames[name].crc, frames[name].counter,
                                              cycle_ms * 1e-3)  # fmt: skip
    codec.profile = profile.__class__(profile.name, profile.source, profile.dbc, profile.db,
                                      profile.signals, frames)  # fmt: skip
    problems: list[str] = []
    preflight.sensor_cycle(t_s_s, "s.toml:scenario.t_s_s", codec, problems, lockstep=lockstep)
    refused = not lockstep and t_s_s < cycle_ms * 1e-3 * (1 - 1e-9)
    assert bool(problems) == refused
    assert all(p.startswith("s.toml:scenario.t_s_s: ") for p in problems)


@pytest.mark.parametrize(("path", "step_s"), [(FAST, 0.001), (DEFAULT_PROFILE, 0.01)])
def test_the_virtual_rig_steps_and_publishes_on_its_profiles_sensor_cycle(path, step_s):
    """0.35 s of rig time: its status frame every 0.1 s carries the plant step count (100
    steps at 1 ms, 10 at 10 ms), and it published Δp once per cycle it ran, far more at
    1 ms than a 10 ms rig could (a stall of the machine costs samples, never adds them)."""
    profile = load_profile(path)
    channel = f"fast-loop-{path.stem}"
    rig_bus = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    codec = RoleCodec(profile)
    rig = VirtualRig(rig_bus, load_scenario(PAPER_1KHZ), codec)
    assert rig.step_s == step_s
    thread = threading.Thread(target=rig.run_realtime, args=(0.35,))
    thread.start()
    thread.join(30)
    frames = []
    while (msg := listener.recv(timeout=0)) is not None:
        frames.append(codec.decode(msg))
    for bus in (rig_bus, listener):
        bus.shutdown()
    status = [roles["rig_tick"] for f, roles in frames if f.name == "RIG_STATUS"]
    assert status == [round(k * 0.1 / step_s) for k in (1, 2, 3)]
    dp = sum(f.name == "DP_SENSOR" for f, _ in frames)
    steps = round(0.35 / step_s)
    assert dp <= steps + 1
    assert step_s == 0.01 or dp > round(0.35 / 0.01) + 1


@given(t_s_s=st.floats(1e-3, 0.5), spin_us=st.floats(0.0, 1e4))
def test_the_spin_is_at_most_a_tenth_of_the_period(t_s_s, spin_us):
    spin = spin_time_s(t_s_s, spin_us * 1e-6)
    assert spin == min(spin_us * 1e-6, MAX_SPIN_SHARE * t_s_s) and spin <= 0.1 * t_s_s
    assert spin_time_s(0.05) == DEFAULT_SPIN_S == 500e-6
    assert math.isclose(spin_time_s(0.001), 100e-6)


@pytest.mark.parametrize(
    ("rate_hz", "profile", "stale_ticks"),
    [(20, None, 2), (100, None, 2), (250, FAST, 3), (500, FAST, 5), (1000, FAST, 10)],
)
def test_a_bench_rate_runs_on_sensors_fast_enough_with_a_10_ms_stale_window(
    tmp_path, rate_hz, profile, stale_ticks
):
    assert bench.FAST_PROFILE == FAST
    assert bench.rate_settings(1.0 / rate_hz) == (profile, stale_ticks)
    sc = load_scenario(bench.scenario_file(tmp_path, "r", 2.0, 1.0 / rate_hz, stale_ticks))
    assert sc.safety.stale_ticks == stale_ticks and sc.t_s_s == 1.0 / rate_hz
