"""Named fault injections on the virtual rig's frames, each with a start time and duration.

A fault acts on one sensor frame (its DBC message name) between ``start_s`` and
``start_s + duration_s`` of the rig's clock:

==============  =====================================================================
drop            the frames are not sent
delay           each frame is sent ``param`` ms late (default 200)
freeze          the last frame before the fault is repeated unchanged (same counter)
corrupt_crc     the CRC byte is flipped
corrupt_payload a payload bit is flipped after the CRC was computed
out_of_range    the signal is sent at ``param`` (default: its raw maximum, beyond the DBC range)
stuck           valid frames, fresh counters, but the value frozen at its last reading
babble          the target's id is flooded with ``param`` frames per ms (default 2)
bus_loss        the bus interface goes down (``ip link set <if> down``) for ``duration``
                seconds of wall time (a lockstep rig's own clock stops with its link)
==============  =====================================================================

Command line: ``--fault NAME:TARGET@START+DURATION[=PARAM]``, e.g.
``--fault drop:DP_SENSOR@5+1``; in a scenario, ``[[fault]]`` tables with the same fields.
"""

from __future__ import annotations

import logging
import re
import time
from collections import deque
from collections.abc import Callable

import can

from drivers.codec import FrameCodec
from rigctl.params import FAULT_TARGETS as TARGETS
from rigctl.params import FAULTS, Fault

log = logging.getLogger("virtual_rig")


_SPEC = re.compile(
    r"^(?P<name>\w+)(:(?P<target>\w+))?@(?P<start>[\d.]+)\+(?P<dur>[\d.]+)(=(?P<param>[-\d.e+]+))?$"
)


def parse_fault(text: str) -> Fault:
    """``NAME:TARGET@START+DURATION[=PARAM]`` (TARGET may be left out for bus_loss)."""
    m = _SPEC.match(text)
    if m is None:
        raise ValueError(f"fault '{text}': expected NAME:TARGET@START+DURATION[=PARAM]")
    param = m["param"]
    return Fault(m["name"], m["target"] or "", float(m["start"]), float(m["dur"]),
                 None if param is None else float(param))  # fmt: skip


class FaultInjector:
    """Sits between the rig's nodes and the bus; without faults it only sends."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        faults: tuple[Fault, ...],
        set_link: Callable[[bool], None] = lambda up: None,
    ) -> None:
        """``set_link(up)`` takes the bus interface down or up (for bus_loss)."""
        self.bus = bus
        self.codec = codec
        self.faults = faults
        self._set_link = set_link
        self._ids = {name: codec.frame_id(name) for name in TARGETS}
        self._last: dict[int, can.Message] = {}  # the newest frame sent, per id
        self._stuck_value: dict[int, float] = {}
        self._delayed: deque[tuple[float, can.Message]] = deque()
        self._link_up_at: float | None = None  # time.monotonic() at which bus_loss ends
        self.injected = dict.fromkeys(FAULTS, 0)
        self.first_wall_s: dict[str, float] = {}  # time.time() of each fault's first action

    def _active(self, now_s: float, frame_id: int | None = None) -> list[Fault]:
        return [f for f in self.faults if f.active(now_s)
                and (frame_id is None or self._ids.get(f.target) == frame_id)]  # fmt: skip

    def send_sample(self, name: str, values: dict[str, float], now_s: float) -> None:
        """Encode a sensor frame and send it through whatever faults are active on it."""
        fid = self._ids[name]
        faults = self._active(now_s, fid)
        signal = next(iter(values))
        for f in faults:
            if f.name == "stuck":
                values = {signal: self._stuck_value.setdefault(fid, values[signal])}
        if not any(f.name == "stuck" for f in faults):
            self._stuck_value.pop(fid, None)
        if any(f.name == "out_of_range" for f in faults):
            msg = self._out_of_range(
                name, signal, next(f for f in faults if f.name == "out_of_range")
            )
        elif any(f.name == "freeze" for f in faults) and fid in self._last:
            msg = self._last[fid]
        else:
            msg = self.codec.encode(name, values)
        for f in faults:
            if f.name == "corrupt_crc":
                msg = _with_byte(msg, 0, msg.data[0] ^ 0xFF)
            elif f.name == "corrupt_payload":
                msg = _with_byte(msg, 3, msg.data[3] ^ 0x10)
        for f in faults:
            self._count(f.name)
        if any(f.name == "drop" for f in faults):
            return
        delay = next((f for f in faults if f.name == "delay"), None)
        if delay is not None:
            self._delayed.append((now_s + 1e-3 * (delay.param or 200.0), msg))
            return
        self._last[fid] = msg
        self.send(msg)

    def _out_of_range(self, name: str, signal: str, fault: Fault) -> can.Message:
        sig = self.codec.db.get_message_by_name(name).get_signal_by_name(signal)
        # default: the largest value the signal's bits hold, beyond its physical range
        raw_max = 2 ** (sig.length - 1 if sig.is_signed else sig.length) - 1
        value = fault.param if fault.param is not None else raw_max * sig.scale + sig.offset
        return self.codec.encode(name, {signal: value}, clip=False)

    def tick(self, now_s: float) -> None:
        """Time-driven faults: delayed frames due, babbling, and the bus going down or up."""
        while self._delayed and self._delayed[0][0] <= now_s:
            self.send(self._delayed.popleft()[1])
        for f in self._active(now_s):
            if f.name == "babble":
                fid = self._ids[f.target]
                junk = can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False)
                for _ in range(round(10 * (f.param or 2.0))):  # per 10 ms plant step
                    self.send(junk)
                self._count("babble")
        loss = next((f for f in self._active(now_s) if f.name == "bus_loss"), None)
        if loss is not None and self._link_up_at is None and "bus_loss" not in self.first_wall_s:
            self._set_link(False)
            self._link_up_at = time.monotonic() + loss.duration_s
            self._count("bus_loss")
            log.warning("fault bus_loss: interface down for %.1f s", loss.duration_s)
        self.restore_link()

    def close(self) -> None:
        """The link comes back whenever the rig stops, even in the middle of a bus loss."""
        if self._link_up_at is not None:
            self._link_up_at = 0.0
            self.restore_link()

    def restore_link(self) -> None:
        """Bring the interface back once the bus loss has lasted its wall-clock duration."""
        if self._link_up_at is not None and time.monotonic() >= self._link_up_at:
            self._set_link(True)
            self._link_up_at = None
            log.warning("fault bus_loss: interface up")

    def _count(self, name: str) -> None:
        self.injected[name] += 1
        if name not in self.first_wall_s:
            self.first_wall_s[name] = time.time()
            log.warning("fault %s active from %.6f", name, self.first_wall_s[name])

    def send(self, msg: can.Message) -> None:
        """Every frame of the rig goes out here, so a link taken down is no crash."""
        try:
            self.bus.send(msg)
        except can.CanError:
            if self._link_up_at is None:  # only a link we took down may refuse frames
                raise


def _with_byte(msg: can.Message, index: int, value: int) -> can.Message:
    data = bytearray(msg.data)
    data[index] = value
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)
