"""Each named fault of the virtual rig against the runtime, in one process (virtual bus).
The same faults run on a real vcan0 in tests/vcan/test_faults_vcan.py."""

import dataclasses
import itertools
import re
import threading
import time
from types import SimpleNamespace

import can
import pytest

import rigctl.control.sdre_pi
from drivers.codec import FrameCodec
from rigctl.control.dare import DareError
from rigctl.params import Fault
from rigctl.runtime.loop import ControlLoop
from rigctl.runtime.rig_io import RigInterface
from rigctl.runtime.safety import Cause, SafetyState
from virtual_rig.faults import parse_fault
from virtual_rig.nodes import VirtualRig

from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime

_channels = itertools.count()
FAULT_AT_S = 2.0
STUCK_FRAMES = 25  # configs/controller.toml [safety]
CODEC = FrameCodec()


def run_with_faults(scenario, faults, *, wait_rearm=False, rearm=None, duration_s=6.0,
                    rig_hook=None):  # fmt: skip
    sc = dataclasses.replace(scenario, duration_s=duration_s)
    loop, rig, outcome, _ = run_over_virtual_bus(sc, lockstep=False, faults=faults,
                                                 wait_rearm=wait_rearm, rearm=rearm,
                                                 rig_hook=rig_hook)  # fmt: skip
    return loop, rig, outcome


def record_sends(sent):
    """A rig hook keeping (wall time, frame) of every frame the rig sends."""

    def hook(rig):
        send = rig.faults.send

        def recorded(msg):
            send(msg)
            sent.append((time.time(), msg))

        rig.faults.send = recorded

    return hook


def first_safe_stop(loop):
    """The loop's first change of state into SAFE_STOP."""
    return next(c for c in loop.transitions if c.new == SafetyState.SAFE_STOP)


def ticks_to_safe_stop(loop, rig, name):
    return (first_safe_stop(loop).wall_s - rig.faults.first_wall_s[name]) / loop.scenario.t_s_s


@pytest.mark.parametrize(
    ("spec", "cause", "max_ticks"),
    [
        ("drop:DP_SENSOR", Cause.RIG_LOST, 2),
        ("delay:OMEGA_M_SENSOR", Cause.RIG_LOST, 2),  # 200 ms late: as if silent
        ("freeze:DP_SENSOR", Cause.RIG_LOST, 2),  # repeated counter: rejected, then stale
        ("corrupt_crc:PUMP_DRIVE_SPEED", Cause.RIG_LOST, 2),
        ("corrupt_payload:DP_SENSOR", Cause.RIG_LOST, 2),
        ("out_of_range:OMEGA_M_SENSOR", Cause.RIG_LOST, 2),
        ("stuck:DP_SENSOR", Cause.SENSOR_STUCK, 6),  # 25 equal frames = 250 ms = 5 ticks
    ],
)
def test_fault_leads_to_safe_stop(paper, spec, cause, max_ticks):
    name = spec.split(":")[0]
    sent = []
    loop, rig, outcome = run_with_faults(paper, [parse_fault(f"{spec}@{FAULT_AT_S}+2")],
                                         rig_hook=record_sends(sent))  # fmt: skip
    assert outcome.exit_code == cause, outcome.message
    # a stop before the fault began is some other loss: its message says which
    assert rig.faults.injected[name] > 0, outcome.message
    if name == "stuck":  # counted in frames, whatever pace a loaded machine left the rig
        dp = CODEC.frame_id("DP_SENSOR")  # thread: the 25th equal value (last reading + 24)
        stuck = [
            t for t, m in sent if m.arbitration_id == dp and t >= rig.faults.first_wall_s[name]
        ]
        safe = first_safe_stop(loop)
        assert 0 < (safe.wall_s - stuck[STUCK_FRAMES - 2]) / paper.t_s_s <= 1.5
    else:
        ticks = ticks_to_safe_stop(loop, rig, name)
        assert 0 < ticks <= max_ticks + 0.5, outcome.message  # +0.5: the phase to the fault
    assert loop.rig.write  # safe values went out: checked on the bus in the vcan tests
    assert loop.safe_stop.at_zero


def rig_was_silent(sent, loop, outcome, slack_s=0.001):
    """Whether the RIG_LOST that ended ``outcome`` is the rig's own: no valid frame of the
    sensor it names left the rig in the stale window before the stop (all-zero data is the
    babble's junk). The window ends ``slack_s`` before the tick's start, which the check
    follows within microseconds, so a frame sent as it ran does not count as missed."""
    fid = int(re.search(r"\(0x([0-9A-Fa-f]+)\)", outcome.message).group(1), 16)
    stop = first_safe_stop(loop).wall_s
    window_s = loop.scenario.safety.stale_ticks * loop.scenario.t_s_s
    return not [t for t, m in sent if m.arbitration_id == fid and bytes(m.data) != bytes(8)
                and stop - window_s < t <= stop - slack_s]  # fmt: skip


def test_babbling_node_is_survived(paper):
    """A flood of junk frames on the Δp id: every one rejected and counted, the loop runs on.

    The rig here is a thread of this process: when the machine holds it for over 2 ticks
    (the flake-checks saw it about once in 20 runs of this file, 50 ms of the rig's cycle
    with 1 ms of CPU: docs/flake-history.md) a RIG_LOST is the right outcome. Such a run
    passes only if the rig's send log shows that silence; a stop while its valid frames
    kept coming fails, as does any other cause."""
    sent = []
    loop, rig, outcome = run_with_faults(paper, [parse_fault(f"babble:DP_SENSOR@{FAULT_AT_S}+1")],
                                         rig_hook=record_sends(sent))  # fmt: skip
    if outcome.exit_code == Cause.RIG_LOST:
        assert rig_was_silent(sent, loop, outcome), outcome.message
    else:
        assert outcome.exit_code == 0, outcome.message
        dp = CODEC.frame_id("DP_SENSOR")
        junk = [m for _, m in sent if m.arbitration_id == dp and bytes(m.data) == bytes(8)]
        assert loop.rig.frame_errors == len(junk) >= 1000
        assert rig.faults.injected["babble"] >= 90


def test_rig_silence_rule_needs_the_whole_window_silent(paper):
    """The rule above on constructed send logs: a valid frame 60 ms before the stop (in the
    2-tick window) refutes the rig's silence; junk there, or the frame 110 ms before, does
    not."""
    stop_wall = 1000.0
    loop = SimpleNamespace(scenario=paper, transitions=[SimpleNamespace(
        new=SafetyState.SAFE_STOP, wall_s=stop_wall)])  # fmt: skip
    outcome = SimpleNamespace(message="RIG_LOST at tick 60: DP_SENSOR (0x100) without a new "
                              "valid frame for 2 ticks, the last 113 ms ago")  # fmt: skip
    dp = CODEC.frame_id("DP_SENSOR")
    valid = can.Message(arbitration_id=dp, data=bytes([1] * 8), is_extended_id=False)
    junk = can.Message(arbitration_id=dp, data=bytes(8), is_extended_id=False)
    assert rig_was_silent([(stop_wall - 0.110, valid), (stop_wall - 0.060, junk)], loop, outcome)
    assert not rig_was_silent([(stop_wall - 0.060, valid)], loop, outcome)


class FailingDesign:
    """Stands in for a feedback's compiled design tick (rigctl/control/_feedback.pyx):
    its Riccati solve fails where ``fails()`` says, as one with no stabilising solution
    would (a function: a deep copy of the controller, as the warm-up step makes, shares
    it)."""

    def __init__(self, kernel, fails):
        self.kernel, self.fails = kernel, fails
        self.trackers = kernel.trackers

    def tick_one(self, *args):
        if self.fails():
            raise DareError("injected: no stabilising solution")
        return self.kernel.tick_one(*args)


def failing_design(monkeypatch, fails):
    """Feedbacks built from here on solve through FailingDesign: ``fails(call)`` with the
    calls counted over all of them."""
    real, calls = rigctl.control.sdre_pi.feedback_kernel, itertools.count()
    monkeypatch.setattr(rigctl.control.sdre_pi, "feedback_kernel",
                        lambda *args: FailingDesign(real(*args), lambda: fails(next(calls))))  # fmt: skip


def test_numerical_failure_is_a_safe_stop_not_a_crash(paper, monkeypatch):
    failing_design(monkeypatch, lambda call: call == 40)
    loop, _, outcome = run_with_faults(paper, [], duration_s=4.0)
    assert outcome.exit_code == Cause.NUMERICAL
    assert "no stabilising solution" in outcome.message
    safe = [c for c in loop.transitions if c.new == SafetyState.SAFE_STOP]
    # solve 40 is tick 39's: the warm-up step before t_0 took the first
    assert safe[0].cause.startswith("NUMERICAL") and safe[0].tick == 39


def test_rearm_after_the_fault_is_gone(paper):
    """With wait_rearm the loop holds the safe values through the fault, refuses to re-arm
    while a sensor is silent, and runs again once the samples are back."""
    asked = itertools.count()
    loop, _, outcome = run_with_faults(
        paper, [Fault("drop", "DP_SENSOR", FAULT_AT_S, 1.0)], wait_rearm=True,
        rearm=lambda: next(asked) in (5, 40),  # once during the fault, once after it
        duration_s=6.0,
    )  # fmt: skip
    assert outcome.exit_code == 0, outcome.message
    states = [(c.new, c.cause) for c in loop.transitions]
    assert [s for s, _ in states] == [
        SafetyState.ARMED, SafetyState.RUNNING, SafetyState.SAFE_STOP,
        SafetyState.SAFE_STOP, SafetyState.ARMED, SafetyState.RUNNING, SafetyState.SAFE_STOP,
    ]  # fmt: skip
    assert "re-arm refused" in states[3][1]
    assert states[-1][1] == "scenario complete"


class LinkSwitch:
    """The controller's side of a virtual bus whose link can be taken down, as
    `ip link set vcan0 down` does on vcan (tests/vcan/test_faults_vcan.py does it for real)."""

    def __init__(self, bus):
        self.bus, self.down, self.recv_while_down = bus, False, 0
        self.channel_info = bus.channel_info

    def send(self, msg, timeout=None):
        if self.down:
            raise can.CanOperationError("Failed to transmit: Network is down [Error Code 100]")
        self.bus.send(msg, timeout)

    def recv(self, timeout=None):
        if self.down:
            self.recv_while_down += 1
            raise can.CanOperationError("Error receiving: Network is down [Error Code 100]")
        return self.bus.recv(timeout)

    def shutdown(self):
        self.bus.shutdown()


def test_bus_loss_waits_for_rearm_without_spinning(paper):
    sc = dataclasses.replace(paper, duration_s=6.0)
    channel = f"rigctl-fault-{next(_channels)}"
    rig_bus = can.Bus(interface="virtual", channel=channel)
    link = LinkSwitch(can.Bus(interface="virtual", channel=channel))
    rig = VirtualRig(rig_bus, sc, faults=(parse_fault(f"bus_loss@{FAULT_AT_S}+1"),),
                     set_link=lambda up: setattr(link, "down", not up))  # fmt: skip
    stop = threading.Event()
    thread = threading.Thread(target=rig.run_realtime, kwargs={"stop": stop.is_set}, daemon=True)
    thread.start()
    loop = ControlLoop(RigInterface(link), sc, wait_rearm=True)
    t_rearm = [None]

    def rearm():  # the operator re-arms one second after the link came back
        if t_rearm[0] is None and not link.down and loop.state == SafetyState.SAFE_STOP:
            t_rearm[0] = time.monotonic() + 1.0
        return t_rearm[0] is not None and time.monotonic() >= t_rearm[0]

    outcome = loop.run(rearm=rearm)
    stop.set()
    thread.join(5)
    rig_bus.shutdown()
    link.shutdown()
    assert outcome.exit_code == 0, outcome.message
    states = [(c.new, c.cause) for c in loop.transitions]
    assert states[2][0] == SafetyState.SAFE_STOP and states[2][1].startswith("BUS_ERROR")
    assert [s for s, _ in states[3:]] == [
        SafetyState.ARMED,
        SafetyState.RUNNING,
        SafetyState.SAFE_STOP,
    ]
    # one second down at 20 Hz: about 20 receive attempts, one a tick, not a spin
    assert 10 <= link.recv_while_down <= 30
