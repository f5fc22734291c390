"""The runtime over a bus, in one process (python-can's virtual bus, the rig in a thread):
lockstep equals `rigctl sim` bit for bit; real time tracks; a lost rig is noticed."""

import dataclasses

import can
import numpy as np
import pytest

from drivers.codec import FrameCodec
from drivers.profile import shipped_quantisers
from rigctl.runtime.rig_io import RigInterface
from rigctl.runtime.safety import Cause, SafetyState
from rigctl.sim import CONTROL_COLUMNS, assemble, report, report_text, simulate

from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime


def merged(scenario, loop, rig):
    return assemble(scenario, np.array(loop.trace.control), np.array(rig.log.rows),
                    np.array(loop.trace.a_closed_loop), np.array(loop.trace.a_observer_error), 1.0)  # fmt: skip


def test_lockstep_equals_simulation_bit_for_bit(paper):
    loop, rig, outcome, _ = run_over_virtual_bus(paper, lockstep=True)
    assert outcome.exit_code == 0 and outcome.ticks == paper.ticks
    sim = simulate(paper)
    n = len(CONTROL_COLUMNS)
    np.testing.assert_array_equal(np.array(loop.trace.control), sim.trace[:, :n])
    np.testing.assert_array_equal(np.array(rig.log.rows), sim.trace[:, n:])
    assert report_text(merged(paper, loop, rig)) == report_text(sim)


def test_realtime_tracks_like_the_simulation(paper):
    """10 s in real time: the asynchronous sampling adds at most two 10 ms sensor cycles of
    dead time, so the torque error may exceed the simulation's by the reference's RMS slope
    times 20 ms, and no more than that plus the noise of a different realisation (20 %)."""
    sc = dataclasses.replace(paper, duration_s=10.0)
    loop, rig, outcome, _ = run_over_virtual_bus(sc, lockstep=False)
    assert outcome.exit_code == 0, outcome.message
    ticks, rows = np.array(rig.log.ticks), np.array(rig.log.rows)
    ref = np.array([sc.tau_m_ref_nm(k * sc.t_s_s) for k in ticks])
    settled = ticks * sc.t_s_s >= 2.0
    rt_rms = np.sqrt(np.mean((rows[settled, 1] - ref[settled]) ** 2))
    sim_rms = report(simulate(sc))["torque_rms_error_nm"]
    t = np.arange(2.0, sc.duration_s, 0.01)
    slope_rms = np.sqrt(np.mean(np.gradient([sc.tau_m_ref_nm(x) for x in t], t) ** 2))
    assert rt_rms <= 1.2 * sim_rms + slope_rms * 0.020
    stats = loop.stats.summary()
    assert stats["ticks"] == sc.ticks
    assert stats["lateness_p50_ms"] >= 0.0


def test_lost_rig_is_noticed_within_two_ticks(paper):
    sc = dataclasses.replace(paper, duration_s=10.0)
    loop, _, outcome, frames = run_over_virtual_bus(sc, lockstep=False, rig_stops_after_s=3.0)
    assert outcome.exit_code == Cause.RIG_LOST
    assert "without a new valid frame for 2 ticks" in outcome.message
    # the rig's last sample reached the controller before tick 60 (3 s); it stopped at most
    # two ticks after
    codec = FrameCodec()
    decoded = [(m, codec.decode(m)) for m in frames]
    sensor_times = [m.timestamp for m, f in decoded if f.name == "DP_SENSOR"]
    commands = [
        (m.timestamp, f) for m, f in decoded if f.name in ("SERVO_P_CMD", "RIGCTL_HEARTBEAT")
    ]
    last_sample = sensor_times[-1]
    hb = [(t, f) for t, f in commands if f.name == "RIGCTL_HEARTBEAT"]
    # the first tick after the rig's last sample used it; the next two had none: stop
    last_tick_with_sample = min(f.values["HB_TICK"] for t, f in hb if t > last_sample)
    assert outcome.ticks - last_tick_with_sample == 2  # noticed within two ticks
    assert hb[-1][1].values["HB_STATE"] == SafetyState.SAFE_STOP
    assert hb[-1][1].values["HB_FAULT"] == Cause.RIG_LOST
    u_p_last = [f for _, f in commands if f.name == "SERVO_P_CMD"][-1]
    assert u_p_last.values["U_P_V"] == 0.0  # safe: swashplate to neutral
    # u_M holds the last plausible estimate of α_M, as the DBC quantises it
    u_m_last = [f for _, f in decoded_commands(decoded, "SERVO_M_CMD")][-1].values["U_M_V"]
    alpha_m_est = loop.trace.control[-1][CONTROL_COLUMNS.index("alpha_m_est")]
    assert u_m_last == shipped_quantisers().u_m_v(alpha_m_est / sc.model.k_m_per_v)


def decoded_commands(decoded, name):
    return [(m.timestamp, f) for m, f in decoded if f.name == name]


def test_runtime_sends_only_the_controllers_frames(paper):
    """The loop's frames went out, and sending one the DBC does not give to RIGCTL fails."""
    sc = dataclasses.replace(paper, duration_s=2.0)
    _, _, outcome, frames = run_over_virtual_bus(sc, lockstep=True)
    assert outcome.exit_code == 0
    codec = FrameCodec()
    sent = {m.arbitration_id for m in frames}
    assert {codec.frame_id(n) for n in ("SERVO_P_CMD", "SERVO_M_CMD", "RIGCTL_HEARTBEAT")} <= sent
    rig_io = RigInterface(can.Bus(interface="virtual", channel="owner-check"))
    with pytest.raises(ValueError, match=r"0x100 \(DP_SENSOR\) is not the controller's"):
        rig_io._send("DP_SENSOR", {"dp_pa": 1.0})
    rig_io.bus.shutdown()


def test_histogram_percentiles_within_one_percent():
    from rigctl.runtime.loop import Histogram

    rng = np.random.default_rng(0)
    samples = rng.lognormal(np.log(2e-3), 0.5, 20_000)
    hist = Histogram()
    for x in samples:
        hist.add(float(x))
    for q in (50, 99):
        assert hist.percentile_s(q) == pytest.approx(np.percentile(samples, q), rel=0.011)
    assert hist.max_s == samples.max()


def test_the_trace_is_written_into_memory_allocated_before_the_run(paper):
    """A tick writes its trace row in place: the run allocates nothing that grows with it
    for the trace (in lists it held ~1.8 kB more a tick, a fresh page every two ticks,
    and on a VM the first touch of a page can wait tens of ms)."""
    before = {}

    def hold(loop):
        t = loop.trace
        before.update(control=t.control.base, timing_s=t.timing_s.base,
                      a_closed_loop=t.a_closed_loop.base,
                      a_observer_error=t.a_observer_error.base)  # fmt: skip

    loop, _, outcome, _ = run_over_virtual_bus(paper, lockstep=True, loop_hook=hold)
    assert outcome.exit_code == 0, outcome.message
    assert loop.trace.control.shape == (paper.ticks, len(CONTROL_COLUMNS))
    for name, allocated in before.items():
        assert getattr(loop.trace, name).base is allocated, name
    assert np.isfinite(loop.trace.timing_s).all()


def test_own_frames_echoed_by_the_bus_are_neither_received_nor_a_second_sender():
    """UDP multicast hands a sender its own frames back: they were recorded as received
    (every command twice in a recording) and would look like another node's. Here
    python-can's virtual bus echoes (receive_own_messages), and a rig sends one sample."""
    channel = "rigctl-echo"
    ctl_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    rig_bus = can.Bus(interface="virtual", channel=channel)
    seen = []
    rig = RigInterface(ctl_bus, on_frame=lambda direction, msg: seen.append(
        (direction, FrameCodec().name(msg.arbitration_id))))  # fmt: skip
    try:
        for k in range(3):
            rig.write(1.0 + k, 2.0)
            rig.heartbeat(SafetyState.RUNNING, Cause.NONE, k)
        rig_bus.send(FrameCodec().encode("DP_SENSOR", {"DP_PA": 1e5}))
        rig.poll(rig.clock() + 0.2, done=lambda: "DP_SENSOR" in rig.samples)
    finally:
        for bus in (ctl_bus, rig_bus):
            bus.shutdown()
    assert [name for direction, name in seen if direction == "rx"] == ["DP_SENSOR"]
    assert sum(direction == "tx" for direction, _ in seen) == 9
    rig.monitor.check_integrity()  # no second sender: raises SafetyFault if it saw one
