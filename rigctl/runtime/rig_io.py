"""The rig as the controller sees it: newest valid samples in, servo commands out.

Like a ros2_control hardware interface, it only reads and writes; the loop decides when.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from drivers.codec import FrameCodec, FrameError
from rigctl.runtime.safety import Cause, SafetyFault
from rigctl.telemetry.record import NullSink, Sink

# sensor frame -> its signal
SENSORS = {
    "DP_SENSOR": "DP_PA",
    "OMEGA_M_SENSOR": "OMEGA_M_RAD_PER_S",
    "PUMP_DRIVE_SPEED": "OMEGA_P_RAD_PER_S",
}
# transducers whose noise makes a long run of equal values a fault (the drive speed is not)
NOISY = ("DP_SENSOR", "OMEGA_M_SENSOR")


class BusError(SafetyFault):
    """The bus refused a frame or reported an error (interface down, bus-off)."""

    def __init__(self, message: str) -> None:
        super().__init__(Cause.BUS_ERROR, message)


@dataclass(frozen=True)
class Sample:
    value: float
    received_s: float  # time.monotonic() at reception
    repeats: int = 0  # how many frames before this one carried the same value


class RigInterface:
    def __init__(
        self, bus: can.BusABC, codec: FrameCodec | None = None, sink: Sink | None = None
    ) -> None:
        self.bus = bus
        self.codec = FrameCodec() if codec is None else codec
        self.sink: Sink = NullSink() if sink is None else sink
        self.samples: dict[str, Sample] = {}
        self.rig_tick: int | None = None  # the newest RIG_STATUS tick
        self.frame_errors = 0
        self.last_error: str | None = None
        self._inbound = frozenset(self.codec.frame_id(n) for n in (*SENSORS, "RIG_STATUS"))

    def poll(self, until_s: float, done: Callable[[], bool] = lambda: False) -> None:
        """Receive and check frames until the monotonic time ``until_s``, or until ``done()``
        holds after a frame."""
        while True:
            try:
                msg = self.bus.recv(timeout=max(0.0, until_s - time.monotonic()))
            except can.CanError as exc:
                time.sleep(max(0.0, until_s - time.monotonic()))  # fail at the pace of ticks
                raise BusError(f"receive failed: {exc}") from exc
            if msg is None:
                return
            self._take(msg)
            if done() or time.monotonic() >= until_s:
                return

    def _take(self, msg: can.Message) -> None:
        self.sink.frame("rx", msg)
        if msg.arbitration_id not in self._inbound:
            return  # our own frames and other nodes' traffic are not ours to check
        if msg.is_error_frame:
            raise BusError(f"error frame on {self.bus.channel_info}")
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            self.frame_errors += 1
            self.last_error = str(exc)
            return
        now = time.monotonic()
        if frame.name in SENSORS:
            value = frame.values[SENSORS[frame.name]]
            old = self.samples.get(frame.name)
            repeats = old.repeats + 1 if old is not None and old.value == value else 0
            self.samples[frame.name] = Sample(value, now, repeats)
        elif frame.name == "RIG_STATUS":
            self.rig_tick = int(frame.values["RIG_TICK"])

    def _send(self, name: str, values: dict[str, float]) -> None:
        msg = self.codec.encode(name, values)
        if msg.arbitration_id not in self.codec.owner_ids:
            raise ValueError(f"frame 0x{msg.arbitration_id:03X} ({name}) is not the controller's")
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            raise BusError(f"send of {name} failed: {exc}") from exc
        self.sink.frame("tx", msg)

    def write(self, u_p_v: float, u_m_v: float) -> None:
        self._send("SERVO_P_CMD", {"U_P_V": u_p_v})
        self._send("SERVO_M_CMD", {"U_M_V": u_m_v})

    def heartbeat(self, state: int, fault: int, tick: int) -> None:
        self._send("RIGCTL_HEARTBEAT", {"HB_STATE": state, "HB_FAULT": fault, "HB_TICK": tick})

    def sync(self, tick: int) -> None:
        self._send("LOCKSTEP_SYNC", {"SYNC_TICK": tick})
