"""Start-up, stops and stalls of the runtime against the virtual rig, in one process
(python-can's virtual bus, the rig in a thread): the arming handshake, late ticks that
drain the queue, a stop request honoured before the next command, safe frames once a tick,
and a rig that resumes its cycle after a stall."""

import dataclasses
import gc
import logging
import math
import re
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.codec import FrameCodec
from drivers.profile import shipped_profile
from rigctl.runtime.safety import Cause, SafetyState
from virtual_rig.faults import parse_fault
from virtual_rig.nodes import ServoAmplifier, VirtualRig

from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime

PLANT_STEP_S = shipped_profile().sensor_cycle_s  # the virtual rig's real-time step

CODEC = FrameCodec()


def short(scenario, duration_s):
    return dataclasses.replace(scenario, duration_s=duration_s)


def decoded(frames, name):
    """(timestamp, values) of the frames of message ``name`` the listener saw (by the DBC,
    without the receiver's counter checks: the listener sees restarts too)."""
    msg = CODEC.db.get_message_by_name(name)
    return [
        (m.timestamp, msg.decode(m.data, decode_choices=False))
        for m in frames
        if m.arbitration_id == msg.frame_id
    ]


def heartbeats(frames):
    return [(v["HB_TICK"], v["HB_STATE"], v["HB_FAULT"]) for _, v in
            decoded(frames, "RIGCTL_HEARTBEAT")]  # fmt: skip


def record_first_check(loop, seen):
    """Wrap the loop's monitor to keep in ``seen``, at its first check, when it forgot the
    pre-arming frames, when each sample of tick 0 was received and how many objects the
    garbage collector had frozen by then."""
    forget, check = loop.monitor.forget, loop.monitor.check

    def forget_and_note():
        seen["forgot_s"] = time.monotonic()
        forget()

    def check_and_note(now_s, **kw):
        seen.setdefault("tick0_received_s", [s.received_s for s in loop.monitor.samples.values()])
        seen.setdefault("frozen", gc.get_freeze_count())
        return check(now_s, **kw)

    loop.monitor.forget, loop.monitor.check = forget_and_note, check_and_note


# ----------------------------------------------------------------- arming


def test_tick_0_computes_on_samples_received_after_the_warm_up(paper):
    seen = {}
    loop, _, outcome, _ = run_over_virtual_bus(
        short(paper, 1.0), lockstep=False, loop_hook=lambda lp: record_first_check(lp, seen)
    )
    assert outcome.exit_code == 0, outcome.message
    assert min(seen["tick0_received_s"]) >= seen["forgot_s"]
    armed = [c for c in loop.transitions if c.new == SafetyState.ARMED]
    assert len(armed) == 1 and armed[0].cause == "every sensor on cycle"


class BacklogBus:
    """A bus whose queue already holds ``backlog`` when the loop starts, as a socket's
    buffer does after the controller's start-up (the kernel dropped what came after)."""

    def __init__(self, bus, backlog):
        self.bus, self.backlog = bus, backlog  # taken from as it is read
        self.channel_info = bus.channel_info

    def recv(self, timeout=None):
        return self.backlog.pop(0) if self.backlog else self.bus.recv(timeout=timeout)

    def send(self, msg, timeout=None):
        self.bus.send(msg, timeout)


def test_a_backlog_cut_off_by_the_kernel_breaks_no_sequence(paper):
    """Frames queued before arming, then a gap (the rig's next frames start its counters
    anew here): the backlog is taken unchecked and every sequence starts again, so the
    run counts no bad frame (taking the backlog as frames counted one break per sensor)."""
    rig_codec = FrameCodec()
    backlog = [rig_codec.encode(name, {signal: value})
               for _ in range(3)
               for name, signal, value in (("DP_SENSOR", "DP_PA", 1e6),
                                           ("OMEGA_M_SENSOR", "OMEGA_M_RAD_PER_S", 1.0),
                                           ("PUMP_DRIVE_SPEED", "OMEGA_P_RAD_PER_S", 100.0))]  # fmt: skip

    def with_backlog(loop):
        loop.rig.bus = BacklogBus(loop.rig.bus, backlog)

    loop, _, outcome, _ = run_over_virtual_bus(short(paper, 0.5), lockstep=False,
                                               rig_starts=((0.3, None),),
                                               loop_hook=with_backlog)  # fmt: skip
    assert outcome.exit_code == 0, outcome.message
    assert not backlog  # it was read
    assert loop.rig.frame_errors == 0, loop.rig.last_error


def test_the_heap_is_frozen_after_the_warm_up_before_arming(paper):
    """A full garbage collection over the libraries' objects takes tens of ms (a stall CI
    saw as a 107 ms late tick): the loop collects once after its warm-up and freezes what
    is left, before arming: frozen by tick 0 (in lockstep, whose rig does not freeze, so by
    the loop)."""
    seen = {}
    gc.unfreeze()
    _, _, outcome, _ = run_over_virtual_bus(
        short(paper, 0.5), lockstep=True, loop_hook=lambda lp: record_first_check(lp, seen)
    )
    assert outcome.exit_code == 0, outcome.message
    assert seen["frozen"] > 10_000  # the libraries' objects, not a handful


def test_rig_started_5_s_after_the_controller_is_waited_for(paper):
    _, _, outcome, frames = run_over_virtual_bus(short(paper, 1.0), lockstep=False,
                                                 rig_starts=((5.0, None),))  # fmt: skip
    assert outcome.exit_code == 0, outcome.message
    assert outcome.ticks == 20
    first_sensor = decoded(frames, "DP_SENSOR")[0][0]
    assert all(t > first_sensor for t, _ in decoded(frames, "SERVO_P_CMD"))


def test_rig_restarted_while_the_controller_waits_arms_on_the_new_rig(paper):
    """The first rig sends two frames per sensor (fewer than arm_cycles) and is gone for
    a second; the new rig's counters start again: one counter break per sensor, which is
    a restart, not a second sender."""
    _, _, outcome, frames = run_over_virtual_bus(
        short(paper, 1.0), lockstep=False, rig_starts=((0.0, 0.015), (1.0, None))
    )
    assert outcome.exit_code == 0, outcome.message
    dp = [t for t, _ in decoded(frames, "DP_SENSOR")]
    gap = int(np.argmax(np.diff(dp)))
    assert np.diff(dp)[gap] >= 0.9  # the restart really left the controller waiting
    assert all(t > dp[gap + 1] for t, _ in decoded(frames, "SERVO_P_CMD"))


def test_sensor_silent_at_start_is_one_line_naming_it(paper):
    _, _, outcome, frames = run_over_virtual_bus(
        short(paper, 2.0), lockstep=False, rig_timeout_s=1.0,
        faults=[parse_fault("drop:OMEGA_M_SENSOR@0+100")],
    )  # fmt: skip
    assert outcome.exit_code == Cause.RIG_LOST
    prefix = "no start: not armed within 1 s: "
    assert outcome.message.startswith(prefix)
    assert "OMEGA_M_SENSOR (0x101): no frame" in outcome.message.removeprefix(prefix).split("; ")
    assert heartbeats(frames) == [(0, SafetyState.SAFE_STOP, Cause.RIG_LOST)]
    assert [v["U_P_V"] for _, v in decoded(frames, "SERVO_P_CMD")] == [0.0]


def test_rig_that_never_comes_names_every_sensor(paper):
    _, _, outcome, _ = run_over_virtual_bus(short(paper, 1.0), lockstep=False, rig_timeout_s=0.5,
                                            rig_starts=((60.0, None),))  # fmt: skip
    assert outcome.exit_code == Cause.RIG_LOST
    for name, fid in (("DP_SENSOR", 0x100), ("OMEGA_M_SENSOR", 0x101), ("PUMP_DRIVE_SPEED", 0x102)):
        assert f"{name} (0x{fid:03X}): no frame" in outcome.message


def test_lockstep_rig_started_late_is_waited_for(paper):
    loop, _, outcome, _ = run_over_virtual_bus(short(paper, 1.0), lockstep=True,
                                               rig_starts=((2.0, None),))  # fmt: skip
    assert outcome.exit_code == 0, outcome.message
    assert len(loop.trace.control) == 20


# ----------------------------------------------------------------- stops and safe frames


def stop_while_waiting_for(tick):
    """A stop request that arrives while the loop waits for ``tick``, and the hook that
    makes it so."""
    flag = threading.Event()

    def hook(loop):
        poll = loop.rig.poll

        def poll_then_maybe_stop(*args, **kw):
            if loop.stats.compute.n == tick:
                flag.set()  # the signal lands during the wait
            return poll(*args, **kw)

        loop.rig.poll = poll_then_maybe_stop

    return flag.is_set, hook


@pytest.mark.parametrize("lockstep", [False, True])
def test_a_stop_during_the_wait_is_honoured_before_the_next_command(paper, lockstep):
    stop, hook = stop_while_waiting_for(20)
    _, _, outcome, frames = run_over_virtual_bus(short(paper, 4.0), lockstep=lockstep,
                                                 stop=stop, loop_hook=hook)  # fmt: skip
    assert outcome.exit_code == 0 and outcome.message == "stopped on request"
    hb = heartbeats(frames)
    assert [t for t, s, _ in hb if s == SafetyState.RUNNING] == list(range(20))
    assert hb[20:] == [(20, SafetyState.SAFE_STOP, Cause.NONE)]
    u_p = [v["U_P_V"] for _, v in decoded(frames, "SERVO_P_CMD")]
    assert len(u_p) == 21 and u_p[-1] == 0.0


def test_a_fault_sends_each_safe_frame_once(paper):
    _, _, outcome, frames = run_over_virtual_bus(short(paper, 6.0), lockstep=False,
                                                 rig_stops_after_s=2.0)  # fmt: skip
    assert outcome.exit_code == Cause.RIG_LOST
    hb = heartbeats(frames)
    safe = [h for h in hb if h[1] == SafetyState.SAFE_STOP]
    assert safe == [(outcome.ticks, SafetyState.SAFE_STOP, Cause.RIG_LOST)]
    assert len(decoded(frames, "SERVO_P_CMD")) == len(hb) == len(decoded(frames, "SERVO_M_CMD"))


# ----------------------------------------------------------------- stalls


def test_a_controller_stall_of_150_ms_drains_the_queue_and_is_no_lost_rig(paper):
    """A stall of three ticks: the late tick takes every queued frame, so its samples are
    the newest, not the oldest; the overdue ticks are counted as misses."""

    def hook(loop):
        poll = loop.rig.poll

        def stalling_poll(*args, **kw):
            if loop.stats.compute.n == 40 and not getattr(loop, "stalled", False):
                loop.stalled = True
                time.sleep(0.15)
            return poll(*args, **kw)

        loop.rig.poll = stalling_poll

    loop, _, outcome, _ = run_over_virtual_bus(short(paper, 4.0), lockstep=False, loop_hook=hook)
    assert outcome.exit_code == 0, outcome.message
    assert loop.stats.misses >= 2


class StallingBus:
    """The rig's bus, whose first receive after ``at_s`` stalls the rig for ``stall_s``."""

    def __init__(self, bus, at_s, stall_s):
        self._bus, self._at, self._stall = bus, time.monotonic() + at_s, stall_s

    def recv(self, timeout=None):
        if self._stall and time.monotonic() >= self._at:
            time.sleep(self._stall)
            self._stall = 0.0
        return self._bus.recv(timeout)

    def __getattr__(self, name):
        return getattr(self._bus, name)


class PausingBus(StallingBus):
    """The rig's bus: a pause of the whole machine at ``at_s``, which ``machine`` announces
    (``paused``) and ends (``resumed``) for the controller as well."""

    def __init__(self, bus, at_s, stall_s, machine):
        super().__init__(bus, at_s, stall_s)
        self.machine = machine

    def recv(self, timeout=None):
        if self._stall and time.monotonic() >= self._at:
            self.machine["paused"].set()
            time.sleep(self._stall)
            self._stall = 0.0
            self.machine["resumed"].set()
        return self._bus.recv(timeout)


def test_a_pause_of_the_whole_machine_is_no_lost_rig(paper):
    """Controller and rig pause together for 300 ms (a VM that was not scheduled): when
    both resume, the rig's first frames are on their way, so the late tick waits two sensor
    cycles for them before it judges staleness."""
    machine = {"paused": threading.Event(), "resumed": threading.Event()}

    def pause_the_controller_too(loop):
        poll = loop.rig.poll

        def paused_poll(*args, **kw):
            if machine["paused"].is_set() and not machine["resumed"].is_set():
                machine["resumed"].wait(5.0)
            return poll(*args, **kw)

        loop.rig.poll = paused_poll

    def rig_hook(rig):
        rig.bus = PausingBus(rig.bus, 1.0, 0.3, machine)

    loop, _, outcome, _ = run_over_virtual_bus(short(paper, 3.0), lockstep=False,
                                               rig_hook=rig_hook,
                                               loop_hook=pause_the_controller_too)  # fmt: skip
    assert outcome.exit_code == 0, outcome.message  # first: a run that ended early says why
    assert machine["resumed"].is_set()
    assert loop.stats.misses >= 4  # the pause was real: six ticks fell due in it


def test_the_rig_resumes_its_cycle_after_a_stall_without_a_burst(paper, caplog):
    """...and says it stalled, and that it spent the stall off the CPU (here a sleep)."""
    rig_bus, spy = (can.Bus(interface="virtual", channel="rig-stall") for _ in range(2))
    rig = VirtualRig(StallingBus(rig_bus, 0.5, 0.3), short(paper, 2.0))
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="virtual_rig"):
        rig.run_realtime(1.5)
    elapsed = time.monotonic() - t0
    stalls = [r.getMessage() for r in caplog.records if "stalled" in r.getMessage()]
    assert len(stalls) == 1, stalls
    m = re.fullmatch(r"the cycle stalled at (\S+) s: (\d+) plant steps fell due at once \(in it "
                     r"(\S+) ms of CPU, \d+ page faults, \d+ involuntary switches\); the "
                     r"controller's last heartbeat: tick -1", stalls[0])  # fmt: skip
    assert m, stalls[0]
    assert 0.0 < float(m.group(1)) < 1.5 and int(m.group(2)) >= 25  # 300 ms: 30 steps
    assert float(m.group(3)) < 100.0  # of the 300 ms
    times = []
    while (m := spy.recv(timeout=0)) is not None:
        if m.arbitration_id == CODEC.frame_id("DP_SENSOR"):
            times.append(m.timestamp)
    for bus in (rig_bus, spy):
        bus.shutdown()
    times = np.array(times)
    # one sample per 10 ms cycle at most: never the 30 samples of the stall at once
    in_window = [np.sum((times >= t) & (times < t + 0.05)) for t in times]
    assert max(in_window) <= 7
    # the plant kept to real time through the stall: 1.5 s of rig time took about as long
    assert elapsed < 1.5 + 0.3
    assert len(times) <= round(1.5 / PLANT_STEP_S) - 20  # the stall's samples were not sent


# ----------------------------------------------------------------- servo amplifiers


@given(st.floats(0.0, 0.0099), st.floats(0.05, 0.5))
def test_amplifier_falls_back_within_its_timeout_of_the_last_command(phase_s, timeout_s):
    amp = ServoAmplifier("u_p_v", timeout_s, hold_on_timeout=False)
    amp.accept({"u_p_v": 4.0}, phase_s)
    j = 1
    while not amp.events:
        assert amp.output(j * PLANT_STEP_S, PLANT_STEP_S) == 4.0 or amp.events
        j += 1
    ((when, what),) = amp.events
    assert timeout_s - PLANT_STEP_S < when - phase_s <= timeout_s + 1e-12
    assert what.startswith("u_p_v fallback: no valid command for")
    assert amp.output(when + PLANT_STEP_S, PLANT_STEP_S) == 0.0  # pump valve to neutral


def test_interleaved_commands_latch_the_amplifier_to_its_fallback(paper):
    """A second command source: its frames break the alive counter sequence of the
    controller's; three breaks in a second latch the pump valve to neutral for good."""
    bus = can.Bus(interface="virtual", channel="two-sources")
    rig = VirtualRig(bus, short(paper, 1.0))
    ours, theirs = FrameCodec(), FrameCodec()
    for _ in range(7):  # a node that has been sending for a while: its counter is elsewhere
        theirs.encode("SERVO_P_CMD", {"U_P_V": 10.0})
    rig._handle(ours.encode("SERVO_P_CMD", {"U_P_V": 1.0}), 0.1)
    assert rig.servo_p.output(0.1, PLANT_STEP_S) == 1.0
    rig._handle(theirs.encode("SERVO_P_CMD", {"U_P_V": 10.0}), 0.11)
    rig._handle(ours.encode("SERVO_P_CMD", {"U_P_V": 1.0}), 0.12)
    assert rig.servo_p.latched is None  # two breaks: a restart or a lost burst, so far
    rig._handle(theirs.encode("SERVO_P_CMD", {"U_P_V": 10.0}), 0.13)
    assert rig.servo_p.latched == "second command source on 0x200"
    assert rig.servo_p.output(0.14, PLANT_STEP_S) == 0.0
    for _ in range(3):
        rig._handle(ours.encode("SERVO_P_CMD", {"U_P_V": 5.0}), 0.3)
    assert rig.servo_p.output(0.3, PLANT_STEP_S) == 0.0  # latched: no command is taken
    bus.shutdown()


def test_the_rig_trace_holds_the_applied_commands_and_the_fallback(paper, tmp_path):
    bus = can.Bus(interface="virtual", channel="trace-check")
    rig = VirtualRig(bus, short(paper, 1.0))
    rig.servo_p.accept({"u_p_v": 2.0}, 0.0)
    for j in range(20):
        rig.servo_p.output(j * PLANT_STEP_S, PLANT_STEP_S)
        rig.log.record(j, tuple(float(j) for _ in range(8)), rig._applied())
    rig.log.save(str(tmp_path / "rig.npz"), rig.events)
    bus.shutdown()
    trace = np.load(tmp_path / "rig.npz")
    assert trace["applied_v"].shape == (20, 2)
    assert trace["applied_v"][0, 0] == 2.0 and trace["applied_v"][-1, 0] == 0.0
    (when,) = trace["event_t_s"]
    assert math.isclose(when, 0.1) and "no valid command for 100 ms" in trace["events"][0]
