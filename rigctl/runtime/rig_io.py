"""The rig as the controller sees it: newest valid samples in, servo commands out.

Like a ros2_control hardware interface, it only reads and writes; the loop decides when.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from drivers.codec import FrameCodec, FrameError
from rigctl.telemetry.record import NullSink, Sink

# sensor frame -> (its signal, the short name used in messages)
SENSORS = {
    "DP_SENSOR": "DP_PA",
    "OMEGA_M_SENSOR": "OMEGA_M_RAD_PER_S",
    "PUMP_DRIVE_SPEED": "OMEGA_P_RAD_PER_S",
}


@dataclass(frozen=True)
class Sample:
    value: float
    received_s: float  # time.monotonic() at reception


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
            msg = self.bus.recv(timeout=max(0.0, until_s - time.monotonic()))
            if msg is None:
                return
            self._take(msg)
            if done() or time.monotonic() >= until_s:
                return

    def _take(self, msg: can.Message) -> None:
        self.sink.frame("rx", msg)
        if msg.arbitration_id not in self._inbound:
            return  # our own frames and other nodes' traffic are not ours to check
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            self.frame_errors += 1
            self.last_error = str(exc)
            return
        now = time.monotonic()
        if frame.name in SENSORS:
            self.samples[frame.name] = Sample(frame.values[SENSORS[frame.name]], now)
        elif frame.name == "RIG_STATUS":
            self.rig_tick = int(frame.values["RIG_TICK"])

    def _send(self, name: str, values: dict[str, float]) -> None:
        msg = self.codec.encode(name, values)
        self.bus.send(msg)
        self.sink.frame("tx", msg)

    def write(self, u_p_v: float, u_m_v: float) -> None:
        self._send("SERVO_P_CMD", {"U_P_V": u_p_v})
        self._send("SERVO_M_CMD", {"U_M_V": u_m_v})

    def heartbeat(self, state: int, fault: int, tick: int) -> None:
        self._send("RIGCTL_HEARTBEAT", {"HB_STATE": state, "HB_FAULT": fault, "HB_TICK": tick})

    def sync(self, tick: int) -> None:
        self._send("LOCKSTEP_SYNC", {"SYNC_TICK": tick})
