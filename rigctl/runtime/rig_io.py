"""The rig as the controller sees it: newest valid samples in, servo commands out.

Like a ros2_control hardware interface, it only reads and writes; the loop decides when.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can

from drivers.codec import FrameError
from drivers.profile import COMMAND_ROLES, SENSOR_ROLES, RoleCodec, default_role_codec
from rigctl.errors import RigctlError
from rigctl.runtime.monitor import MonitorLimits, Sample, SensorMonitor, SensorSpec

# frames read after a late tick's deadline at most: a full 1 Mbit/s bus carries ~400 per
# 50 ms tick, so this drains any honest backlog and bounds a babbling node's hold on us
DRAIN_LIMIT = 4000
ECHOES_KEPT = 64  # own frames remembered to tell their echoes from a second sender's


class BusError(RigctlError, RuntimeError):
    """The bus refused a frame or reported an error (interface down, bus-off); the loop
    turns it into the safe stop with Cause.BUS_ERROR."""


def sensor_specs(codec: RoleCodec) -> dict[str, SensorSpec]:
    """The sensor frames by message name, in the order of rigctl.names.Measurements: id,
    cycle, and whether noise makes a long run of equal values a fault (the profile's)."""
    specs = {}
    for role in SENSOR_ROLES:
        m = codec.profile.role(role)
        specs[m.message] = SensorSpec(codec.codec.frame_id(m.message),
                                      codec.profile.frames[m.message].cycle_s, m.stuck)  # fmt: skip
    return specs


def reception_s(msg: can.Message, now_s: float) -> float:
    """The frame's reception time on the clock that reads ``now_s`` now. python-can stamps
    frames with the kernel's wall-clock reception time (SocketCAN, UDP) or the send time
    (virtual bus); a frame read late is as old as that says, not as old as the moment it
    was read."""
    age_s = time.time() - msg.timestamp if msg.timestamp > 0.0 else 0.0
    return now_s - min(max(age_s, 0.0), 3600.0)


def _ignore(direction: str, msg: can.Message) -> None:
    """No telemetry of frames."""


class RigInterface:
    """Frames in, checked and handed to the sensor monitor; commands out.

    ``poll`` receives until a time on ``clock`` and then drains whatever is still queued,
    so a late tick works on the newest samples. The controller's own frames come back on
    some buses (UDP multicast): those it sent are dropped as echoes; any other frame with
    its ids is a second sender's, reported to the monitor. Like a ros2_control hardware
    interface it only reads and writes; the loop decides when.

    Parameters
    ----------
    bus : can.BusABC
        The controller's bus handle.
    codec : RoleCodec, optional
        Frames <-> the controller's signals by a rig profile (drivers.profile), with the
        integrity checks the profile gives each frame; the shipped layout's by default.
    clock : callable() -> float
        The monotonic time [s] that ``poll``'s deadlines and the samples' reception
        times are on (CLOCK_MONOTONIC by default); the loop reads the same clock.
    on_frame : callable(direction, msg), optional
        Gets every frame received ("rx") or sent ("tx"); the loop sets it.

    Notes
    -----
    ``poll`` changes ``monitor`` (samples, integrity findings), ``rig_tick``,
    ``frame_errors`` and ``last_error``; ``write``, ``heartbeat`` and ``sync`` send one
    frame each (two for write). All of them raise :class:`BusError` when the bus refuses
    a frame or reports an error frame.
    """

    def __init__(
        self,
        bus: can.BusABC,
        codec: RoleCodec | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[str, can.Message], None] | None = None,
    ) -> None:
        self.bus = bus
        self.codec = default_role_codec() if codec is None else codec
        self.clock = clock
        # every frame received ("rx") or sent ("tx"), for telemetry
        self.on_frame: Callable[[str, can.Message], None] = on_frame or _ignore
        # the loop's monitor, which gets every valid sample and every integrity finding
        self.monitor = SensorMonitor(sensor_specs(self.codec), MonitorLimits.unchecked())
        self.rig_tick: int | None = None  # the newest RIG_STATUS tick
        self.frame_errors = 0
        self.last_error: str | None = None
        profile, frames = self.codec.profile, self.codec.codec
        self._sensor_of = {profile.role(r).message: r for r in SENSOR_ROLES}
        status = profile.role("rig_tick").message if profile.has("rig_tick") else None
        self._status_id = None if status is None else frames.frame_id(status)
        self._inbound = frozenset(
            {frames.frame_id(n) for n in self._sensor_of} | {self._status_id} - {None}
        )
        # the command frames in the order they go out, each with every role it carries
        self._command_messages = list(dict.fromkeys(profile.role(r).message for r in COMMAND_ROLES))
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=ECHOES_KEPT)

    @property
    def samples(self) -> dict[str, Sample]:
        return self.monitor.samples

    def poll(
        self, until_s: float, done: Callable[[], bool] = lambda: False, spin_s: float = 0.0
    ) -> None:
        """Receive and check frames until the monotonic time ``until_s`` or until ``done()``
        holds after a frame; then take every frame already queued (at most DRAIN_LIMIT).

        The last ``spin_s`` before ``until_s`` are spent polling the bus without sleeping:
        a thread woken from a sleep runs when the scheduler gets to it, one that spins is
        already running."""
        while not done():
            remaining = until_s - self.clock()
            if remaining <= 0.0:
                break
            if (msg := self._recv(max(remaining - spin_s, 0.0))) is not None:
                self._take(msg)
            elif spin_s <= 0.0:
                return  # timed out: nothing is queued
        for _ in range(DRAIN_LIMIT):
            if (msg := self._recv(0.0)) is None:
                return
            self._take(msg)

    def discard_backlog(self) -> int:
        """Take whatever queued up while nobody read (at most DRAIN_LIMIT frames) without
        checking it, then restart every alive-counter sequence; returns how many frames.

        While the controller starts (the sinks, the warm-up) the socket's buffer fills,
        then the kernel drops what arrives: the backlog is old, and the first frame after
        it breaks each sender's sequence although nothing is wrong with the link. The
        frames still reach the telemetry hook."""
        taken = 0
        while taken < DRAIN_LIMIT and (msg := self._recv(0.0)) is not None:
            self.on_frame("rx", msg)
            taken += 1
        self.codec.codec.forget_received()
        return taken

    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_s)
        except can.CanError as exc:
            time.sleep(max(0.0, timeout_s))  # fail at the pace of ticks
            raise BusError(f"receive failed: {exc}") from exc

    def _take(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        frames = self.codec.codec
        if fid in frames.owner_ids and not msg.is_error_frame:
            key = (fid, bytes(msg.data))
            if key in self._sent:
                self._sent.remove(key)  # our own frame, echoed by the bus
            else:
                self.on_frame("rx", msg)
                self.monitor.foreign_frame(f"{frames.name(fid)} (0x{fid:03X})")
            return
        self.on_frame("rx", msg)
        if msg.is_error_frame:
            raise BusError(f"error frame on {self.bus.channel_info}")
        if fid not in self._inbound:
            return  # other nodes' traffic is not ours to check
        try:
            frame, roles = self.codec.decode(msg)
        except FrameError as exc:
            self.frame_errors += 1
            self.last_error = str(exc)
            if exc.sequence and fid != self._status_id:
                self.monitor.sequence_break(frames.name(fid), reception_s(msg, self.clock()))
            return
        role = self._sensor_of.get(frame.name)
        if role is not None:  # a float: cantools decodes an integer scale to an int
            self.monitor.observe(frame.name, float(roles[role]), reception_s(msg, self.clock()))
        elif fid == self._status_id:
            self.rig_tick = int(roles["rig_tick"])

    def _send(self, name: str, values: dict[str, float]) -> None:
        """Message ``name`` with the roles it carries from ``values`` (SI units)."""
        msg = self.codec.encode(name, values)
        if msg.arbitration_id not in self.codec.codec.owner_ids:
            raise ValueError(f"frame 0x{msg.arbitration_id:03X} ({name}) is not the controller's")
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            raise BusError(f"send of {name} failed: {exc}") from exc
        self._sent.append((msg.arbitration_id, bytes(msg.data)))
        self.on_frame("tx", msg)

    def write(self, u_p_v: float, u_m_v: float) -> None:
        """The servo commands: u_P [V], then u_M [V], in the profile's command frames (the
        DBC quantises them; SERVO_P_CMD and SERVO_M_CMD in the shipped layout); raises
        BusError."""
        values = {"u_p_v": u_p_v, "u_m_v": u_m_v}
        for message in self._command_messages:
            self._send(message, values)

    def heartbeat(self, state: int, fault: int, tick: int) -> None:
        """The heartbeat (RIGCTL_HEARTBEAT): the SafetyState, the Cause and the tick where
        the profile carries them; raises BusError."""
        values = {"hb_state": state, "hb_fault": fault, "hb_tick": tick}
        self._send(self.codec.message_of("hb_state"), values)

    def sync(self, tick: int) -> None:
        """The lockstep sync (LOCKSTEP_SYNC) of ``tick``: the virtual rig advances by T_s;
        raises BusError."""
        self._send(self.codec.message_of("sync_tick"), {"sync_tick": tick})
