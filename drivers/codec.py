"""Physical values <-> CAN signal values, with ``hst_rig.dbc`` as the single source of scaling.

The simulation quantises its measurements and commands with :class:`SignalQuantiser`,
which uses cantools' own conversion of the DBC signal, so a value that went through the
simulation is bit-for-bit the value that a CAN round trip would give.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import can
import cantools
import fastcrc
import numpy as np
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import LinearConversion, LinearIntegerConversion

from rigctl.errors import RigctlError

DEFAULT_DBC = Path(__file__).with_name("hst_rig.dbc")

# Physical signals the control loop exchanges with the rig, by DBC message and signal name.
DP_SIGNAL = ("DP_SENSOR", "DP_PA")
OMEGA_M_SIGNAL = ("OMEGA_M_SENSOR", "OMEGA_M_RAD_PER_S")
OMEGA_P_SIGNAL = ("PUMP_DRIVE_SPEED", "OMEGA_P_RAD_PER_S")
U_P_SIGNAL = ("SERVO_P_CMD", "U_P_V")
U_M_SIGNAL = ("SERVO_M_CMD", "U_M_V")


# What the project needs of a DBC: every message with its E2E header and its signals.
REQUIRED = {
    "LOCKSTEP_SYNC": ("SYNC_TICK",),
    "DP_SENSOR": ("DP_PA",),
    "OMEGA_M_SENSOR": ("OMEGA_M_RAD_PER_S",),
    "PUMP_DRIVE_SPEED": ("OMEGA_P_RAD_PER_S",),
    "SERVO_P_CMD": ("U_P_V",),
    "SERVO_M_CMD": ("U_M_V",),
    "RIGCTL_HEARTBEAT": ("HB_STATE", "HB_FAULT", "HB_TICK"),
    "RIG_STATUS": ("RIG_VALVES_NEUTRAL", "RIG_FAULT_ACTIVE", "RIG_TICK"),
}


class DbcError(RigctlError, ValueError):
    """The DBC file lacks what the project needs; the message names the file and key."""


@cache
def load_database(path: Path = DEFAULT_DBC) -> Database:
    """The rig's frame layout, checked against REQUIRED (cached: the DBC is data)."""
    try:
        db = cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise DbcError(f"{path}: cannot read the DBC: {exc}") from None
    assert isinstance(db, Database)
    names = {m.name: m for m in db.messages}
    for message, signals in REQUIRED.items():
        if message not in names:
            raise DbcError(f"{path}:{message}: required message missing")
        msg = names[message]
        have = [s.name for s in msg.signals]
        for name in (*signals,):
            if name not in have:
                raise DbcError(f"{path}:{message}.{name}: required signal missing")
        if len(have) < 2 or not (have[0].endswith("_CRC") and have[1].endswith("_COUNTER")):
            raise DbcError(f"{path}:{message}: must start with its _CRC and _COUNTER signals")
        if "E2EDataId" not in msg.dbc.attributes:
            raise DbcError(f"{path}:{message}.E2EDataId: attribute missing")
    return db


def signal(message: str, name: str, path: Path = DEFAULT_DBC) -> Signal:
    return load_database(path).get_message_by_name(message).get_signal_by_name(name)


def profile2_crc(data: bytes | bytearray, data_id: int) -> int:
    """AUTOSAR E2E profile 2's CRC of a frame: CRC-8/AUTOSAR (polynomial 0x2F) over its
    bytes after the CRC byte, then the message's data id. cantools.autosar's
    compute_profile2_crc to the bit (tests/test_codec.py), but by a compiled CRC (fastcrc,
    0.4 µs a frame here) instead of crccheck's bitwise loop (8 µs, 15 µs to check): every
    frame sent and received is protected, several per tick."""
    return fastcrc.crc8.autosar(bytes(data[1:]) + bytes((data_id,)))


class SignalQuantiser:
    """Clip a physical value to the DBC range of a signal, then round it to its resolution.

    Rounding is cantools' ``numeric_scaled_to_raw`` (Python's round-half-to-even), the same
    call ``Database.encode_message`` makes, so ``q(x) == decode(encode(x))``.
    """

    def __init__(self, sig: Signal) -> None:
        if sig.minimum is None or sig.maximum is None:
            raise ValueError(f"DBC signal {sig.name} has no physical range")
        self.name = sig.name
        self.minimum = float(sig.minimum)
        self.maximum = float(sig.maximum)
        self.resolution = float(sig.scale)
        self._conversion = sig.conversion
        # bound once: rigctl sim quantises five values a tick
        self._to_raw, self._to_scaled = (
            sig.conversion.numeric_scaled_to_raw,
            sig.conversion.raw_to_scaled,
        )

    def __call__(self, value: float) -> float:
        return float(self._to_scaled(self._to_raw(min(max(value, self.minimum), self.maximum))))

    def on_array(self, values: np.ndarray) -> np.ndarray:
        """The same for an array of values, element for element (rigctl's batch of runs).
        cantools' linear conversions round (x - offset) / scale half to even, as np.rint
        does, and scale back by raw · scale + offset; other conversions go one by one."""
        clipped = np.minimum(np.maximum(values, self.minimum), self.maximum)
        if np.isnan(clipped).any():  # as round() refuses it one by one
            raise ValueError(f"{self.name}: cannot quantise NaN")
        conv = self._conversion
        if isinstance(conv, LinearConversion | LinearIntegerConversion) and not conv.is_float:
            return np.rint((clipped - conv.offset) / conv.scale) * conv.scale + conv.offset
        return np.array([self(float(v)) for v in clipped.ravel()]).reshape(clipped.shape)


class FrameError(RigctlError, ValueError):
    """A received frame failed a check; the message names the frame id and the reason.

    ``sequence`` marks a frame whose CRC holds but whose alive counter breaks the sender's
    sequence (a jump beyond ``MAX_DELTA_COUNTER``, or a repeated counter with other data):
    the sign of a second node sending with the same id, which a receiver counts apart
    from corruption and from a frozen sender's repeated frames."""

    def __init__(self, frame_id: int, reason: str, *, sequence: bool = False) -> None:
        super().__init__(f"frame 0x{frame_id:03X}: {reason}")
        self.frame_id = frame_id
        self.reason = reason
        self.sequence = sequence


@dataclass(frozen=True)
class Frame:
    """A checked frame: its DBC message name and physical signal values."""

    name: str
    values: dict[str, float]
    counter: int
    timestamp_s: float


@dataclass(frozen=True)
class FrameSpec:
    """A message's integrity header: its CRC and alive-counter signals (None: the device
    sends none) and its cycle time [s] (0: event-driven)."""

    message: str
    crc: str | None
    counter: str | None
    cycle_s: float


@dataclass(frozen=True)
class _Layout:
    message: Message
    data_id: int | None  # None: no CRC
    crc: str | None
    counter: str | None
    payload: tuple[Signal, ...]


COUNTER_MODULUS = 15  # E2E profile 2: the alive counter runs 0..14
# E2E profile 2's MaxDeltaCounter: one lost frame between two received ones is tolerated
MAX_DELTA_COUNTER = 2
SYNC_HELLO = 0xFFFFFFFF  # LOCKSTEP_SYNC tick meaning "send the samples of tick 0"


class FrameCodec:
    """Builds and checks the rig's frames: DBC scaling (cantools), AUTOSAR E2E profile 2
    CRC-8 (cantools.autosar) and alive counters. Every frame of the project goes through
    here; nothing else packs bytes.

    Each instance keeps the alive counters of one node: the counter it sends per message,
    and the last one it accepted per message.
    """

    def __init__(
        self, db: Database | None = None, frames: Mapping[str, FrameSpec] | None = None
    ) -> None:
        """``frames`` (a rig profile's, drivers.profile) names each message's CRC and
        counter signal, or none; a message it leaves out is not this codec's. Without it,
        every message of ``db`` starts with its CRC and counter (drivers/hst_rig.dbc)."""
        self.db = load_database() if db is None else db
        self._layouts: dict[int, _Layout] = {}
        for msg in self.db.messages:
            if frames is None:
                crc, counter = msg.signals[0].name, msg.signals[1].name
            elif msg.name in frames:
                crc, counter = frames[msg.name].crc, frames[msg.name].counter
            else:
                continue
            data_id = None if crc is None else int(msg.dbc.attributes["E2EDataId"].value)
            payload = tuple(s for s in msg.signals if s.name not in (crc, counter))
            self._layouts[msg.frame_id] = _Layout(msg, data_id, crc, counter, payload)
        self.owner_ids = frozenset(fid for fid, lay in self._layouts.items()
                                   if "RIGCTL" in lay.message.senders)  # fmt: skip
        self._by_name = {lay.message.name: lay for lay in self._layouts.values()}
        self._tx_counter: dict[int, int] = {}
        self._rx_last: dict[int, tuple[int, bytes]] = {}  # per id: counter and data accepted

    def payload_signals(self) -> dict[str, tuple[str, ...]]:
        """Per message name, the signals a decoded frame's values hold (no E2E header)."""
        return {name: tuple(s.name for s in lay.payload) for name, lay in self._by_name.items()}

    def forget_received(self) -> None:
        """Forget the alive counters accepted so far: each id's next frame starts its
        sequence anew (frames lost while nobody read are no sign of a second sender)."""
        self._rx_last.clear()

    def frame_id(self, name: str) -> int:
        return self._by_name[name].message.frame_id

    def name(self, frame_id: int) -> str:
        return self._layouts[frame_id].message.name

    def cycle_time_s(self, name: str) -> float:
        """The message's GenMsgCycleTime, in s (0 where the DBC gives none)."""
        attr = self._by_name[name].message.dbc.attributes.get("GenMsgCycleTime")
        return 0.0 if attr is None else 1e-3 * float(attr.value)

    def encode(self, name: str, values: dict[str, float], *, clip: bool = True) -> can.Message:
        """A frame of message ``name``; physical values are clipped to their DBC range
        (a transducer or amplifier saturates), then scaled and protected. ``clip=False``
        (fault injection only) sends values beyond the range that the signal's bits hold."""
        lay = self._by_name[name]
        fid = lay.message.frame_id
        signals: dict[str, float] = {}
        if lay.counter is not None:
            counter = self._tx_counter.get(fid, -1) + 1
            self._tx_counter[fid] = counter % COUNTER_MODULUS
            signals[lay.counter] = counter % COUNTER_MODULUS
        if lay.crc is not None:
            signals[lay.crc] = 0
        for sig in lay.payload:
            value = values[sig.name]
            signals[sig.name] = min(max(value, sig.minimum), sig.maximum) if clip else value
        # strict=False: the values were clipped to their ranges just now (or, clip=False,
        # are meant to leave them); cantools' own check would repeat that (8 µs a frame)
        data = bytearray(lay.message.encode(signals, strict=False))
        if lay.data_id is not None:
            data[0] = profile2_crc(data, lay.data_id)
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    def decode(self, frame: can.Message) -> Frame:
        """Check and decode a received frame; raises :class:`FrameError`."""
        fid = frame.arbitration_id
        lay = self._layouts.get(fid)
        if lay is None or frame.is_extended_id:
            raise FrameError(fid, "unknown frame id")
        if frame.dlc != lay.message.length or len(frame.data) != lay.message.length:
            raise FrameError(fid, f"DLC {frame.dlc}, expected {lay.message.length}")
        data = bytes(frame.data)
        if lay.data_id is not None and profile2_crc(data, lay.data_id) != data[0]:
            raise FrameError(fid, "CRC mismatch")
        decoded = lay.message.decode(data, decode_choices=False)
        counter = -1  # a frame without an alive counter
        if lay.counter is not None:
            counter = self._check_counter(fid, int(decoded[lay.counter]), data)
        values = {}
        for sig in lay.payload:
            value = float(decoded[sig.name])
            if not (math.isfinite(value) and sig.minimum <= value <= sig.maximum):
                raise FrameError(
                    fid, f"{sig.name} = {value!r} outside [{sig.minimum}, {sig.maximum}]"
                )
            values[sig.name] = value
        return Frame(lay.message.name, values, counter, frame.timestamp)

    def _check_counter(self, fid: int, counter: int, data: bytes) -> int:
        """The alive counter of a frame that has one: in range, and continuing the
        sender's sequence (E2E profile 2); raises FrameError."""
        if counter >= COUNTER_MODULUS:
            raise FrameError(fid, f"alive counter {counter} out of range")
        last = self._rx_last.get(fid)
        if last is not None:
            delta = (counter - last[0]) % COUNTER_MODULUS
            if delta == 0 and data == last[1]:
                raise FrameError(fid, f"alive counter {counter} repeated")
            if delta == 0 or delta > MAX_DELTA_COUNTER:
                # resynchronise on it (AUTOSAR: a sender restarted or a burst was lost), but
                # reject it: a second sender shows as one such break after another
                self._rx_last[fid] = (counter, data)
                what = "repeated with other data" if delta == 0 else f"after {last[0]}"
                raise FrameError(fid, f"alive counter {counter} {what}", sequence=True)
        self._rx_last[fid] = (counter, data)  # the sequence holds, whatever the payload
        return counter
