"""The sensor monitor's decisions, with time as an argument: no bus, no process, no sleep."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.profile import default_role_codec
from rigctl.runtime.monitor import MonitorLimits, SensorMonitor
from rigctl.runtime.rig_io import sensor_specs
from rigctl.runtime.safety import Cause, SafetyFault

CYCLE_S = 0.01
SENSORS = sensor_specs(default_role_codec())


def monitor(arm_cycles=5, stale_ticks=2, stuck_frames=25) -> SensorMonitor:
    return SensorMonitor(SENSORS, MonitorLimits(0.05, stale_ticks, stuck_frames, arm_cycles))


def feed(mon, t0, n, *, cycle_s=CYCLE_S, skip=(), value=None):
    """n frames of every sensor (but those in ``skip``) on ``cycle_s`` from t0, noisy values
    unless ``value`` is given; returns the time of the last."""
    t = t0
    for i in range(n):
        t = t0 + i * cycle_s
        for j, name in enumerate(SENSORS):
            if name not in skip:
                mon.observe(name, value if value is not None else 1e5 + 17 * i + j, t)
    return t


def test_the_dbc_gives_every_sensor_its_10_ms_cycle():
    assert {spec.cycle_s for spec in SENSORS.values()} == {CYCLE_S}


@given(st.integers(2, 20), st.integers(0, 40))
def test_arms_after_exactly_arm_cycles_frames_on_cycle(arm_cycles, n):
    mon = monitor(arm_cycles)
    last = feed(mon, 100.0, n)
    ready = mon.arming_status(last + 0.001) is None
    assert ready == (n >= arm_cycles)


def test_a_gap_restarts_the_count():
    mon = monitor(5)
    t = feed(mon, 100.0, 4)
    t = feed(mon, t + 0.05, 4)  # the rig restarted: 50 ms of silence
    why = mon.arming_status(t)
    assert why is not None and "4 of 5 frames on its 10 ms cycle" in why
    t = feed(mon, t + CYCLE_S, 1)
    assert mon.arming_status(t) is None


def test_a_silent_sensor_is_named_with_its_id():
    mon = monitor(3)
    t = feed(mon, 100.0, 10, skip=("OMEGA_M_SENSOR",))
    assert mon.arming_status(t) == "OMEGA_M_SENSOR (0x101): no frame"


def test_arming_needs_the_newest_frame_to_be_recent():
    mon = monitor(3)
    t = feed(mon, 100.0, 10)
    assert mon.arming_status(t + 0.5 * CYCLE_S) is None
    why = mon.arming_status(t + 0.2)
    assert why is not None and "silent for 200 ms" in why


def test_forget_drops_what_was_heard_before():
    mon = monitor(3)
    t = feed(mon, 100.0, 10)
    mon.forget()
    assert "no frame" in mon.arming_status(t)


def test_catching_up_after_a_stall_is_not_a_lost_rig():
    """After a stall the real-time loop runs the overdue ticks back to back: no new frame
    can arrive between them, yet the samples are only milliseconds old. Staleness is age."""
    mon = monitor()
    t = feed(mon, 100.0, 5)
    for _ in range(3):  # three overdue ticks within a millisecond
        mon.check(t + 0.007, by_ticks=False)
    with pytest.raises(SafetyFault, match=r"DP_SENSOR \(0x100\) .* for 2 ticks, the last 107 ms"):
        mon.check(t + 0.107, by_ticks=False)


@given(st.floats(0.0, 0.2))
def test_real_time_staleness_is_the_age_in_whole_ticks(age_s):
    mon = monitor(stale_ticks=2)
    t = feed(mon, 100.0, 3)
    if int(((t + age_s) - t) / 0.05) >= 2:  # the age as the monitor computes it
        with pytest.raises(SafetyFault) as err:
            mon.check(t + age_s, by_ticks=False)
        assert err.value.cause == Cause.RIG_LOST
    else:
        assert len(mon.check(t + age_s, by_ticks=False)) == len(SENSORS)


def test_lockstep_staleness_counts_ticks_without_a_new_frame():
    mon = monitor(stale_ticks=2)
    t = feed(mon, 100.0, 1)
    mon.check(t, by_ticks=True)
    mon.check(t + 10.0, by_ticks=True)  # one tick without: still fine, however long it took
    with pytest.raises(SafetyFault, match="for 2 ticks"):
        mon.check(t + 20.0, by_ticks=True)


def test_a_transducer_repeating_one_value_is_stuck_but_the_drive_speed_is_not():
    mon = monitor(stuck_frames=25)
    t = feed(mon, 100.0, 24, value=5.0)
    mon.check(t, by_ticks=False)  # 24 equal frames: not yet
    t = feed(mon, t + CYCLE_S, 1, value=5.0)
    with pytest.raises(SafetyFault, match=r"DP_SENSOR \(0x100\) stuck at 5 for 25 frames") as e:
        mon.check(t, by_ticks=False)
    assert e.value.cause == Cause.SENSOR_STUCK


def test_the_values_come_in_the_order_of_the_sensors():
    mon = monitor()
    for name, value in zip(SENSORS, (3.0, 2.0, 1.0), strict=True):
        mon.observe(name, value, 100.0)
    assert mon.check(100.0, by_ticks=False) == (3.0, 2.0, 1.0)


def test_a_frame_with_the_controllers_id_from_another_node_is_a_second_sender():
    mon = monitor()
    t = feed(mon, 100.0, 3)
    mon.foreign_frame("SERVO_P_CMD (0x200)")
    with pytest.raises(SafetyFault, match=r"SERVO_P_CMD \(0x200\): 1 frame") as err:
        mon.check(t, by_ticks=False)
    assert err.value.cause == Cause.SECOND_SENDER


@given(st.lists(st.floats(0.0, 3.0), min_size=1, max_size=12))
def test_counter_breaks_mean_a_second_sender_only_when_two_fall_within_a_second(times):
    mon = monitor()
    times = sorted(times)
    for t in times:
        mon.sequence_break("DP_SENSOR", 100.0 + t)
    feed(mon, 103.0, 2)
    last = times[-1]
    recent = [t for t in times if t >= last - 1.0]
    if len(recent) >= mon.limits.sequence_breaks == 2:
        with pytest.raises(SafetyFault, match=r"DP_SENSOR \(0x100\): alive counter broken"):
            mon.check(103.01, by_ticks=False)
    else:
        mon.check(103.01, by_ticks=False)
