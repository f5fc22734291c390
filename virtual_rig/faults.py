"""Named fault injections on the virtual rig's frames, each with a start time and duration.

A fault acts on one sensor frame between ``start_s`` and ``start_s + duration_s`` of the
rig's clock. The target names the sensor by its frame in the shipped layout (DP_SENSOR,
OMEGA_M_SENSOR, PUMP_DRIVE_SPEED), whatever frame the rig's profile sends it in:

==============  =====================================================================
drop            the frames are not sent
delay           each frame is sent ``param`` ms late (default 200, in (0, 10000] ms)
freeze          the last frame before the fault is repeated unchanged (same counter)
corrupt_crc     byte 0 is flipped (the CRC, where the frame has one)
corrupt_payload a payload bit is flipped after the CRC was computed
out_of_range    the signal is sent at ``param``: beyond its DBC range, within what its bits
                hold (default: its raw maximum)
stuck           valid frames, fresh counters, but the value frozen at its last reading
babble          the target's id is flooded with ``param`` frames per ms (default 2, in
                [0.1, 10]: a 1 Mbit/s bus carries at most ~9)
bus_loss        the bus interface goes down (``ip link set <if> down``) for ``duration``
                seconds of wall time, at most 60 (a lockstep rig's own clock stops with
                its link)
==============  =====================================================================

Only delay, out_of_range and babble take a ``param``; start and duration are finite
seconds (start >= 0, duration > 0). Every field is checked when the fault is parsed
(rigctl.params.fault_problems), so nothing is refused when the fault fires.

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

from drivers.profile import RoleCodec
from rigctl.params import FAULT_TARGETS as TARGETS
from rigctl.params import FAULTS, ConfigError, Fault, fault_problems

log = logging.getLogger("virtual_rig")

# the sensor a fault target names, by its role in a rig profile
TARGET_ROLES = {"DP_SENSOR": "dp_pa", "OMEGA_M_SENSOR": "omega_m_rad_per_s",
                "PUMP_DRIVE_SPEED": "omega_p_rad_per_s"}  # fmt: skip


_SPEC = re.compile(
    r"^(?P<name>\w+)(:(?P<target>\w+))?@(?P<start>[^+=]+)\+(?P<dur>[^=]+)(=(?P<param>.+))?$"
)


def _float(text: str | None) -> float | str | None:
    """A number as a float; anything else as given, for fault_problems to refuse."""
    try:
        return None if text is None else float(text)
    except ValueError:
        return text


def parse_fault(text: str) -> Fault:
    """``NAME:TARGET@START+DURATION[=PARAM]`` (TARGET may be left out for bus_loss); a
    ConfigError names the spec, the field and the allowed range."""
    m = _SPEC.match(text)
    if m is None:
        raise ConfigError(f"--fault '{text}': expected NAME:TARGET@START+DURATION[=PARAM]")
    fields = (m["name"], m["target"] or "", _float(m["start"]), _float(m["dur"]),
              _float(m["param"]))  # fmt: skip
    problems = fault_problems(*fields)
    if problems:
        raise ConfigError(*(f"--fault '{text}': {key}: {why}" for key, why in problems))
    return Fault(*fields)  # type: ignore[arg-type]


class FaultInjector:
    """Sits between the rig's nodes and the bus; without faults it only sends."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: RoleCodec,
        faults: tuple[Fault, ...],
        set_link: Callable[[bool], None] = lambda up: None,
        stop: Callable[[], bool] = lambda: False,
    ) -> None:
        """``set_link(up)`` takes the bus interface down or up (for bus_loss); ``stop()``
        is the rig's stop request, which ends any burst of frames in the middle."""
        self.bus = bus
        self.stop = stop
        self.codec = codec
        self.faults = faults
        self._set_link = set_link
        self._message = {name: codec.message_of(TARGET_ROLES[name]) for name in TARGETS}
        self._ids = {name: codec.codec.frame_id(m) for name, m in self._message.items()}
        self._last: dict[int, can.Message] = {}  # the newest frame sent, per id
        self._stuck_value: dict[int, float] = {}
        self._delayed: deque[tuple[float, can.Message]] = deque()
        self._link_up_at: float | None = None  # time.monotonic() at which bus_loss ends
        self.injected = dict.fromkeys(FAULTS, 0)
        self.first_wall_s: dict[str, float] = {}  # time.time() of each fault's first action

    def _active(self, now_s: float, frame_id: int | None = None) -> list[Fault]:
        return [f for f in self.faults if f.active(now_s)
                and (frame_id is None or self._ids.get(f.target) == frame_id)]  # fmt: skip

    def send_sample(self, name: str, value: float, now_s: float) -> None:
        """Encode sensor ``name``'s frame (a target name) with ``value`` (SI) and send it
        through whatever faults are active on it."""
        fid = self._ids[name]
        faults = self._active(now_s, fid)
        for f in faults:
            if f.name == "stuck":
                value = self._stuck_value.setdefault(fid, value)
        if not any(f.name == "stuck" for f in faults):
            self._stuck_value.pop(fid, None)
        if any(f.name == "out_of_range" for f in faults):
            msg = self._out_of_range(name, next(f for f in faults if f.name == "out_of_range"))
        elif any(f.name == "freeze" for f in faults) and fid in self._last:
            msg = self._last[fid]
        else:
            msg = self.codec.encode(self._message[name], {TARGET_ROLES[name]: value})
        for f in faults:
            if f.name == "corrupt_crc":
                msg = _with_byte(msg, 0, msg.data[0] ^ 0xFF)
            elif f.name == "corrupt_payload":
                msg = _with_byte(msg, 3, msg.data[3] ^ 0x10)
        for f in faults:
            self._count(f.name, now_s)
        if any(f.name == "drop" for f in faults):
            return
        delay = next((f for f in faults if f.name == "delay"), None)
        if delay is not None:
            assert delay.param is not None  # Fault fills in the default
            self._delayed.append((now_s + 1e-3 * delay.param, msg))
            return
        self._last[fid] = msg
        self.send(msg)

    def _out_of_range(self, name: str, fault: Fault) -> can.Message:
        """The target's signal at ``param`` in its DBC unit (TODO with another profile
        than the shipped one: the default and the check of param are the shipped DBC's)."""
        assert fault.param is not None  # Fault fills in the default: the raw maximum
        role = TARGET_ROLES[name]
        return self.codec.encode(self._message[name], {role: self.codec.profile.role(role).to_si(
            fault.param)}, clip=False)  # fmt: skip

    def tick(self, now_s: float) -> None:
        """Time-driven faults: delayed frames due, babbling, and the bus going down or up.
        Each burst is bounded (the frames held by delay; babble's at most 100 per 10 ms
        step) and ends at once on the stop request."""
        while self._delayed and self._delayed[0][0] <= now_s and not self.stop():
            self.send(self._delayed.popleft()[1])
        for f in self._active(now_s):
            if f.name == "babble":
                assert f.param is not None  # Fault fills in the default
                fid = self._ids[f.target]
                junk = can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False)
                for _ in range(round(10 * f.param)):  # per 10 ms plant step
                    if self.stop():
                        return
                    self.send(junk)
                self._count("babble", now_s)
        loss = next((f for f in self._active(now_s) if f.name == "bus_loss"), None)
        if loss is not None and self._link_up_at is None and "bus_loss" not in self.first_wall_s:
            self._set_link(False)
            self._link_up_at = time.monotonic() + loss.duration_s
            self._count("bus_loss", now_s)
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

    def _count(self, name: str, now_s: float) -> None:
        """One more action of fault ``name`` at the rig's time ``now_s`` (s since its start:
        the scenario's clock), told once."""
        self.injected[name] += 1
        if name not in self.first_wall_s:
            self.first_wall_s[name] = time.time()
            log.warning("fault %s active from %.3f s", name, now_s)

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
