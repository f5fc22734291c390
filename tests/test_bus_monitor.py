"""`rigctl monitor`: every frame the DBC knows, with its rate, age and failed checks, from
a bus handle that cannot send; the same in Rerun, read back by Rerun's own reader."""

import dataclasses
import math
import threading

import can
import pytest

from drivers.codec import FrameCodec
from rigctl.bus_monitor import BusWatch, ReadOnlyBus, watch
from rigctl.cli import main
from rigctl.telemetry.rerun_link import parse_rerun_mode
from rigctl.telemetry.rerun_monitor import MonitorView, health_path, signal_path
from virtual_rig.nodes import VirtualRig

from .test_telemetry_rerun import rows_by_entity

pytestmark = pytest.mark.realtime

RIG_IDS = {0x100, 0x101, 0x102, 0x301}  # the sensors, the pump drive, RIG_STATUS


def watch_running_rig(paper, channel, view=None):
    """1.5 s of the monitor on an in-memory bus beside a real-time virtual rig (a thread);
    the tables, the watch, and the ids of every frame a spy saw on the bus."""
    rig_bus, watched, spy = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    rig = VirtualRig(rig_bus, dataclasses.replace(paper, duration_s=3.0))
    thread = threading.Thread(target=rig.run_realtime, args=(2.0,), daemon=True)
    thread.start()
    tables = []
    try:
        bus = ReadOnlyBus(watched)
        assert not hasattr(bus, "send")
        w = watch(bus, 1.5, 0.5, tables.append, view=view)
    finally:
        thread.join(5)
        seen = {m.arbitration_id for m in iter(lambda: spy.recv(timeout=0), None)}
        for b in (rig_bus, watched, spy):
            b.shutdown()
    return tables, w, seen


def test_a_running_rig_is_shown_at_its_cycles_and_nothing_is_sent(paper):
    tables, w, seen = watch_running_rig(paper, "rigctl-monitor")
    assert len(tables) == 3 and "DP_SENSOR" in tables[-1]
    assert seen == RIG_IDS  # the rig's frames only: the monitor sent none
    # at the newest Δp frame; the rig is a thread here: a stall of the machine (up to
    # ~100 ms seen) takes frames out of the 1 s window, so half the cycle rate is the floor
    rows = {r[0]: r for r in w.rows(w.messages[0x100].last_s)}
    for name in ("DP_SENSOR", "OMEGA_M_SENSOR", "PUMP_DRIVE_SPEED"):
        _, _, rate, age, bad, _ = rows[name]
        assert 50 <= int(rate) <= 110 and int(age) <= 100 and bad == "0", rows[name]
    assert 5 <= int(rows["RIG_STATUS"][2]) <= 12
    assert "DP_PA" in rows["DP_SENSOR"][5] and rows["SERVO_P_CMD"][3] == "-"  # never seen


def test_failed_checks_are_counted_with_the_last_reason():
    codec, w = FrameCodec(), BusWatch()
    good = codec.encode("DP_SENSOR", {"DP_PA": 2.0e5})
    bad = can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 0xFF])
                      + bytes(good.data[1:]), is_extended_id=False)  # fmt: skip
    w.take(good, 0.0)
    w.take(bad, 0.01)
    w.take(can.Message(arbitration_id=0x7FF, data=b"\0"), 0.02)
    row = next(r for r in w.rows(0.02) if r[0] == "DP_SENSOR")
    assert row[3] == "20" and row[4] == "1 (CRC mismatch)" and "DP_PA 200000 Pa" in row[5]
    assert w.unknown == 1


def test_the_rerun_view_has_every_valid_frame_and_each_tables_health(paper, tmp_path):
    path = tmp_path / "monitor.rrd"
    names = FrameCodec().payload_signals()
    view = MonitorView(parse_rerun_mode(f"save:{path}"), "monitor-test", names)
    try:
        tables, w, seen = watch_running_rig(paper, "rigctl-monitor-rerun", view)
    finally:
        view.close()
    assert len(tables) == 3 and seen == RIG_IDS  # with Rerun on, still nothing sent
    counts, scalars = rows_by_entity(path)
    for stats in w.messages.values():
        for signal in names[stats.name]:
            entity = "/" + signal_path(stats.name, signal)
            assert counts.get(entity, 0) == stats.valid, (entity, stats.valid)  # every one
        health = scalars["/" + health_path(stats.name)]
        assert sorted(health) == [1, 2, 3]  # one row a table, on the table's count
    dp = scalars["/" + signal_path("DP_SENSOR", "DP_PA")]
    assert dp[w.messages[0x100].valid] == [w.messages[0x100].values["DP_PA"]]  # the newest
    rate, age, failed = scalars["/" + health_path("DP_SENSOR")][3]
    assert rate > 0 and age < 1e3 and failed == 0
    assert math.isnan(scalars["/" + health_path("SERVO_P_CMD")][3][1])  # never seen: no age


def test_monitor_refuses_a_bad_rerun_mode_before_opening_the_bus(capsys):
    assert main(["monitor", "--bus", "virtual:x", "--rerun", "save:"]) == 2
    assert "--rerun 'save:': give the file" in capsys.readouterr().err
