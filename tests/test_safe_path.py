"""The safe path never fails: a failure injected at each step of a tick (and of the
warm-up) ends in SAFE_STOP with its cause and exit code, and the bus shows a SAFE_STOP
heartbeat with that cause, u_P = 0 V and a finite u_M: no exception escapes the loop.
A second sender, of commands or of samples, is a safe stop within two ticks."""

import dataclasses
import math
import threading
import time

import can
import pytest

from drivers.codec import FrameCodec
from rigctl.runtime.safety import Cause, SafetyState
from virtual_rig.nodes import VirtualRig

from .test_faults import failing_design
from .test_startup import decoded, heartbeats, short
from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime

TICK = 30
# These tests are about injected failures and second senders, not lost sensors: their
# scenario tolerates the longest silence the configuration allows (stale_ticks · T_s of
# 0.5 s), so that an in-process rig thread starved by a loaded machine is not what ends
# the run. Staleness itself is tested in test_monitor, test_startup and test_faults.
TOLERANT_STALE_TICKS = 10


def tolerant(scenario, duration_s):
    sc = short(scenario, duration_s)
    return dataclasses.replace(
        sc, safety=dataclasses.replace(sc.safety, stale_ticks=TOLERANT_STALE_TICKS)
    )


CODEC = FrameCodec()


class Injected(Exception):
    """A failure the test put there."""


def once_at(tick, loop, fail):
    """A wrapper that calls ``fail`` instead of the wrapped function once, at ``tick``."""

    def wrap(real):
        def wrapped(*args, **kw):
            if loop.stats.compute.n == tick and not getattr(wrapped, "done", False):
                wrapped.done = True
                return fail(real, *args, **kw)
            return real(*args, **kw)

        return wrapped

    return wrap


def raise_(exc):
    def fail(real, *args, **kw):
        raise exc

    return fail


def nan_argument(index):
    def fail(real, *args, **kw):
        args = list(args)
        args[index] = math.nan
        return real(*args, **kw)

    return fail


# where the failure goes: (object path from the loop, attribute, failure, cause)
INJECTIONS = {
    "read_raises": ("monitor", "check", raise_(Injected("read")), Cause.INTERNAL),
    "step_raises_linalg": ("controller", "step", raise_(ArithmeticError("x")), Cause.NUMERICAL),
    "step_raises_defect": ("controller", "step", raise_(KeyError("x")), Cause.INTERNAL),
    "nan_torque_reference": ("controller", "step", nan_argument(3), Cause.NUMERICAL),
    "nan_dp_measurement": ("controller", "step", nan_argument(0), Cause.NUMERICAL),
    "write_raises": ("rig", "write", raise_(Injected("write")), Cause.INTERNAL),
    "heartbeat_raises": ("rig", "heartbeat", raise_(Injected("hb")), Cause.INTERNAL),
    "sink_tick_raises": ("sink", "tick", raise_(Injected("sink")), Cause.INTERNAL),
}


def inject(where, attr, fail):
    def hook(loop):
        target = loop
        for part in where.split("."):
            target = getattr(target, part)
        setattr(target, attr, once_at(TICK, loop, fail)(getattr(target, attr)))

    return hook


def assert_safe_on_the_bus(frames, cause):
    hb = heartbeats(frames)
    assert hb[-1][1:] == (SafetyState.SAFE_STOP, cause)
    assert decoded(frames, "SERVO_P_CMD")[-1][1]["U_P_V"] == 0.0
    u_m = decoded(frames, "SERVO_M_CMD")[-1][1]["U_M_V"]
    assert math.isfinite(u_m) and 0.0 < u_m <= 10.0


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
@pytest.mark.parametrize("case", sorted(INJECTIONS))
def test_failure_in_a_tick_ends_in_the_safe_state(paper, case, lockstep):
    where, attr, fail, cause = INJECTIONS[case]
    # the NaN measurement is caught by the plausibility check of the next tick's estimate
    loop, _, outcome, frames = run_over_virtual_bus(tolerant(paper, 3.0), lockstep=lockstep,
                                                    loop_hook=inject(where, attr, fail))  # fmt: skip
    assert outcome.exit_code == cause, outcome.message
    assert abs(outcome.ticks - TICK) <= 1, outcome.message  # the tick it was injected in
    assert_safe_on_the_bus(frames, cause)
    assert loop.safe_path_errors == []


def test_warm_up_failure_is_numerical_with_safe_frames(paper, monkeypatch):
    """A Riccati equation the design cannot solve (here: made to fail) stops before arming,
    as NUMERICAL (exit 5), with the safe values on the bus."""

    failing_design(monkeypatch, lambda call: True)
    _, _, outcome, frames = run_over_virtual_bus(short(paper, 1.0), lockstep=False)
    assert outcome.exit_code == Cause.NUMERICAL
    assert outcome.message.startswith("no start: warm-up step failed: injected")
    assert heartbeats(frames) == [(0, SafetyState.SAFE_STOP, Cause.NUMERICAL)]
    assert_safe_on_the_bus(frames, Cause.NUMERICAL)


def test_a_bus_that_refuses_the_safe_frames_does_not_crash_the_stop(paper):
    """The link goes at tick 30 for good: the tick's write fails, the safe frames too; the
    loop ends with BUS_ERROR and says the safe frames did not go out (the amplifiers' alive
    timeout is then what brings the valves to their fallback)."""

    def hook(loop):
        send = loop.rig.bus.send

        def send_until_tick_30(msg, timeout=None):
            if loop.stats.compute.n >= TICK:
                raise can.CanOperationError("Network is down")
            return send(msg, timeout)

        loop.rig.bus.send = send_until_tick_30

    loop, _, outcome, _ = run_over_virtual_bus(tolerant(paper, 3.0), lockstep=False, loop_hook=hook)
    assert outcome.exit_code == Cause.BUS_ERROR
    assert "on the way: tick 30: send of SERVO_P_CMD failed" in outcome.message
    assert loop.safe_path_errors


def test_a_stop_while_the_rig_never_comes_is_prompt(paper):
    """Waiting to arm checks the stop request: a stop 0.3 s into a 10 s wait ends it."""
    asked = threading.Event()
    timer = threading.Timer(0.3, asked.set)
    timer.start()
    t0 = time.monotonic()
    _, _, outcome, frames = run_over_virtual_bus(short(paper, 1.0), lockstep=False,
                                                 rig_timeout_s=10.0, rig_starts=((60.0, None),),
                                                 stop=asked.is_set)  # fmt: skip
    assert outcome.message == "stopped on request before arming"
    assert time.monotonic() - t0 < 5.0  # not the rig timeout
    assert heartbeats(frames) == [(0, SafetyState.SAFE_STOP, Cause.NONE)]


# ----------------------------------------------------------------- a second sender


def spoofer(channel, name, values, start_s, period_s=0.01, count=100):
    """Another node on the bus sending frames of ``name`` with valid CRCs and its own
    alive counter, from ``start_s`` on; returns the thread and the times it sent."""
    sent = []

    def run():
        bus = can.Bus(interface="virtual", channel=channel)
        codec = FrameCodec()
        for _ in range(7):  # it has been counting for a while: its counter is elsewhere
            codec.encode(name, values)
        time.sleep(start_s)
        for _ in range(count):
            bus.send(codec.encode(name, values))
            sent.append(time.monotonic())
            time.sleep(period_s)
        bus.shutdown()

    thread = threading.Thread(target=run, daemon=True)
    return thread, sent


@pytest.mark.parametrize(
    ("name", "values", "what"),
    [
        ("SERVO_P_CMD", {"U_P_V": 10.0}, "SERVO_P_CMD (0x200): "),  # a command at full flow
        ("DP_SENSOR", {"DP_PA": 3e7}, "DP_SENSOR (0x100): alive counter broken"),
    ],
)
def test_spoofed_frames_with_valid_crcs_are_a_safe_stop_within_two_ticks(paper, name, values,
                                                                         what):  # fmt: skip
    spoof = {}

    def hook(loop):
        thread, spoof["sent"] = spoofer(loop.rig.bus.channel_id, name, values, start_s=2.0)
        thread.start()

    loop, _, outcome, frames = run_over_virtual_bus(tolerant(paper, 6.0), lockstep=False,
                                                    loop_hook=hook)  # fmt: skip
    assert outcome.exit_code == Cause.SECOND_SENDER, outcome.message
    assert what in outcome.message
    safe = next(c for c in loop.transitions if c.new == SafetyState.SAFE_STOP)
    first_spoof_wall_s = time.time() - time.monotonic() + spoof["sent"][0]
    assert 0.0 < (safe.wall_s - first_spoof_wall_s) / paper.t_s_s <= 2.0
    spoofed = CODEC.db.get_message_by_name(name)

    def is_spoof(m):
        return m.arbitration_id == spoofed.frame_id and all(
            spoofed.decode(m.data)[k] == pytest.approx(v) for k, v in values.items()
        )

    ours = [m for m in frames if not is_spoof(m)]
    assert len(ours) < len(frames)  # the spoofer's frames were on the bus, and are left out
    assert_safe_on_the_bus(ours, Cause.SECOND_SENDER)  # the spoofer may go on after it
    # the rig, given every frame of the bus in order, latches its amplifiers to neutral
    replayed = VirtualRig(can.Bus(interface="virtual", channel="replay"), short(paper, 6.0))
    for msg in frames:
        frame = replayed._handle(msg, msg.timestamp)
        if frame is not None and frame[0] == "RIGCTL_HEARTBEAT":
            replayed._controller_stopped(frame[1], msg.timestamp)
    replayed.bus.shutdown()
    assert replayed.servo_p.latched is not None
    assert replayed.servo_p.output(frames[-1].timestamp, 0.01) == 0.0
