"""The lockstep virtual rig ends promptly when its controller has gone without a word, and
tells the times of its faults on the scenario's clock."""

import itertools
import logging
import threading
import time

import can
import pytest

from drivers.codec import SYNC_HELLO, FrameCodec
from drivers.profile import default_role_codec
from virtual_rig.faults import FaultInjector, parse_fault
from virtual_rig.nodes import VirtualRig

_channels = itertools.count()


def lockstep_rig(scenario, timeouts_asked: list | None = None, **timeouts):
    """A lockstep rig thread on a fresh virtual channel; its end: (error, seconds run).
    With ``timeouts_asked``, the timeout of each of the rig's receives is appended to it."""
    channel = f"rigctl-rig-end-{next(_channels)}"
    rig_bus = can.Bus(interface="virtual", channel=channel)
    ended: dict = {}
    if timeouts_asked is not None:
        receive = rig_bus.recv

        def recorded(timeout=None):
            timeouts_asked.append(timeout)
            return receive(timeout=timeout)

        rig_bus.recv = recorded

    def run() -> None:
        start = time.monotonic()
        try:
            VirtualRig(rig_bus, scenario).run_lockstep(**timeouts)
        except TimeoutError as exc:
            ended["error"] = str(exc)
        finally:
            ended["after_s"] = time.monotonic() - start
            rig_bus.shutdown()

    return threading.Thread(target=run, daemon=True), channel, ended


def hello_then_silence(scenario, timeouts_asked: list | None = None, **timeouts) -> dict:
    """A lockstep rig (lockstep_rig) sent one SYNC_HELLO, then nothing; its end."""
    thread, channel, ended = lockstep_rig(scenario, timeouts_asked, **timeouts)
    thread.start()
    controller = can.Bus(interface="virtual", channel=channel)
    try:
        controller.send(FrameCodec().encode("LOCKSTEP_SYNC", {"SYNC_TICK": SYNC_HELLO}))
        thread.join(10)
    finally:
        controller.shutdown()
    assert not thread.is_alive()
    return ended


def test_a_controller_gone_silent_ends_the_rig_after_the_silence_timeout(paper):
    """The controller asked for tick 0's samples, then died without its SAFE_STOP
    heartbeat (killed, or the frame lost): the rig waited 60 s for it."""
    ended = hello_then_silence(paper, start_timeout_s=30.0, silence_timeout_s=0.3)
    assert ended["error"] == "lockstep: no frame from the controller for 0.3 s at tick 0"
    assert 0.3 <= ended["after_s"] < 3.0


def test_before_the_controllers_first_frame_the_rig_waits_its_start_timeout(paper):
    """The controller's start (imports, warm-up, certificate gate) may take long."""
    thread, _, ended = lockstep_rig(paper, start_timeout_s=1.0, silence_timeout_s=0.1)
    thread.start()
    thread.join(10)
    assert ended["error"] == "lockstep: no frame from the controller for 1 s at tick 0"
    assert ended["after_s"] >= 1.0


@pytest.mark.parametrize("now_s", [0.0, 1.25, 79.95])
def test_a_faults_first_action_is_logged_on_the_scenario_clock(caplog, now_s):
    """Was the wall clock's epoch seconds (``fault drop active from 1797301163.194957``)."""
    bus = can.Bus(interface="virtual", channel=f"rigctl-rig-end-{next(_channels)}")
    try:
        faults = FaultInjector(bus, default_role_codec(), (parse_fault("drop:DP_SENSOR@0+100"),))
        with caplog.at_level(logging.WARNING, logger="virtual_rig"):
            faults.send_sample("DP_SENSOR", 1e5, now_s)
            faults.send_sample("DP_SENSOR", 1e5, now_s + 0.01)
    finally:
        bus.shutdown()
    assert [r.getMessage() for r in caplog.records] == [f"fault drop active from {now_s:.3f} s"]


@pytest.mark.parametrize("spin_s", [0.0, 0.05])
def test_after_a_frame_the_rig_polls_without_waiting_for_its_spin(paper, spin_s):
    """`virtual-rig --lockstep --spin-us`: the controller's next frame comes within about
    a millisecond, and a rig that sleeps for it wakes later than one already running."""
    timeouts: list[float] = []
    ended = hello_then_silence(paper, timeouts, silence_timeout_s=0.3, spin_s=spin_s)
    assert ended["error"] == "lockstep: no frame from the controller for 0.3 s at tick 0"
    waits = [t for t in timeouts if t > 0.0]
    assert waits and all(t == 0.05 for t in waits)  # after the spin, 50 ms waits as before
    polls = len(timeouts) - len(waits)
    assert polls > 0 if spin_s > 0.0 else polls == 0


class ScriptedController:
    """The controller's frames at set times of a clock that each receive moves on; the
    timeout of the rig's first receive after each frame is kept."""

    channel_info = "scripted controller"

    def __init__(self, frames_at_s: list[float]):
        self.now_s = 0.0
        self.frames_at_s = list(frames_at_s)
        self.first_after_frame: list[float] = []
        self._just_delivered = False
        self.codec = FrameCodec()

    def monotonic(self) -> float:
        return self.now_s

    def send(self, msg, timeout=None) -> None:
        pass

    def recv(self, timeout=None):
        if self._just_delivered:
            self.first_after_frame.append(timeout)
            self._just_delivered = False
        if self.frames_at_s and self.frames_at_s[0] <= self.now_s + timeout:
            self.now_s = max(self.now_s, self.frames_at_s.pop(0))
            self._just_delivered = True
            return self.codec.encode("LOCKSTEP_SYNC", {"SYNC_TICK": SYNC_HELLO})
        self.now_s += max(timeout, 1e-6)
        return None

    def shutdown(self) -> None:
        pass


def test_the_rig_spins_only_after_a_frame_that_came_within_the_spin(paper, monkeypatch):
    """A frame long after the one before (a slow guest, a crowded machine) is followed by a
    sleep, not a spin; frames in quick succession by a spin again."""
    bus = ScriptedController([0.001, 0.5, 0.502])  # the spin: 10 ms
    monkeypatch.setattr("virtual_rig.nodes.time", bus)
    with pytest.raises(TimeoutError, match=r"no frame from the controller for 1 s"):
        VirtualRig(bus, paper).run_lockstep(silence_timeout_s=1.0, spin_s=0.01)
    assert bus.first_after_frame == [0.0, 0.05, 0.0]
