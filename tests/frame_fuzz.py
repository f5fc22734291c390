"""Property-based fuzzing of the frame checks (drivers/codec.py), shared by the test suite
(a few thousand frames) and scripts/fuzz_decoder.py (>= 100 000).

Invalid frames are made by construction from a valid one, in the classes the checks are
guaranteed to catch: a burst of 1 to 8 flipped bits anywhere after the CRC byte (CRC-8
detects every burst up to its width, counted in its own MSB-first bit order), a changed CRC byte, a wrong DLC, an unknown or
extended id, a repeated alive counter, a value beyond its DBC range (with a correct
CRC). Random garbage is checked only for "no exception but FrameError escapes": a random
payload passes an 8-bit CRC one time in 256 and is then valid by the protocol's own rule.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import can
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import strategies as st

from drivers.codec import FrameCodec, FrameError, load_database

DB = load_database()
MESSAGES = [m for m in DB.messages if m.name != "LOCKSTEP_SYNC"]  # SYNC has no range
KNOWN_IDS = {m.frame_id for m in DB.messages}
MUTATIONS = ("burst", "crc_byte", "dlc", "unknown_id", "extended", "repeat", "range")


@dataclass
class Tally:
    valid: int = 0
    valid_round_trips: int = 0
    invalid: int = 0
    invalid_rejected: int = 0
    garbage: int = 0
    escaped: list[str] = field(default_factory=list)
    accepted_invalid: list[str] = field(default_factory=list)


def physical_values(draw, msg):
    values = {}
    for sig in msg.signals[2:]:
        raw = draw(st.integers(int((sig.minimum - sig.offset) / sig.scale),
                               int((sig.maximum - sig.offset) / sig.scale)))  # fmt: skip
        values[sig.name] = raw * sig.scale + sig.offset
    return values


@st.composite
def cases(draw):
    """(message, values, mutation or None, mutation parameter, garbage frame)."""
    msg = draw(st.sampled_from(MESSAGES))
    values = physical_values(draw, msg)
    mutation = draw(st.sampled_from((None, *MUTATIONS)))
    param = draw(st.integers(0, 2**31))
    garbage = can.Message(
        arbitration_id=draw(st.sampled_from(sorted(KNOWN_IDS)) | st.integers(0, 0x7FF)),
        data=draw(st.binary(min_size=0, max_size=8)),
        is_extended_id=False,
    )
    return msg, values, mutation, param, garbage


def mutate(codec: FrameCodec, frame: can.Message, msg, mutation: str, param: int) -> can.Message:
    data = bytearray(frame.data)
    fid = frame.arbitration_id
    if mutation == "burst":
        # 1..8 bits, first and last flipped, contiguous in the order the CRC reads them:
        # CRC-8/AUTOSAR takes each byte most significant bit first
        width = 1 + param % 8
        start = 8 + (param >> 3) % (8 * (len(data) - 1) - width + 1)
        pattern = 1 | (1 << (width - 1)) | ((param >> 12) & ((1 << width) - 1))
        for b in range(width):
            if pattern >> b & 1:
                data[(start + b) // 8] ^= 0x80 >> ((start + b) % 8)
    elif mutation == "crc_byte":
        data[0] ^= 1 + param % 255
    elif mutation == "dlc":
        data = data[: param % 8] if param % 2 else data + bytes(1 + param % 4)
    elif mutation == "unknown_id":
        free = sorted(set(range(0x800)) - KNOWN_IDS)
        fid = free[param % len(free)]
    elif mutation == "extended":
        return can.Message(arbitration_id=fid, data=data, is_extended_id=True)
    elif mutation == "range":
        sig = msg.signals[2 + param % (len(msg.signals) - 2)]
        raw_max = 2 ** (sig.length - 1 if sig.is_signed else sig.length) - 1
        if sig.maximum >= raw_max * sig.scale + sig.offset:
            return mutate(codec, frame, msg, "crc_byte", param)  # the bits hold no more
        values = dict(codec.db.decode_message(fid, bytes(data), decode_choices=False))
        values[sig.name] = raw_max * sig.scale + sig.offset
        data = bytearray(msg.encode(values, strict=False))
        data[0] = compute_profile2_crc(bytes(data), int(msg.dbc.attributes["E2EDataId"].value))
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def check(case, tally: Tally) -> None:
    msg, values, mutation, param, garbage = case
    tx, rx = FrameCodec(), FrameCodec()
    frame = tx.encode(msg.name, values)
    try:
        if mutation is None:
            tally.valid += 1
            tally.valid_round_trips += rx.decode(frame).values == values
        elif mutation == "repeat":
            rx.decode(frame)
            tally.invalid += 1
            try:
                rx.decode(frame)
            except FrameError:
                tally.invalid_rejected += 1
        else:
            tally.invalid += 1
            bad = mutate(tx, frame, msg, mutation, param)
            try:
                rx.decode(bad)
            except FrameError:
                tally.invalid_rejected += 1
            else:
                tally.accepted_invalid.append(f"{mutation}({param}) of {frame} -> {bad}")
        tally.garbage += 1
        with contextlib.suppress(FrameError):
            FrameCodec().decode(garbage)
    except Exception as exc:  # counting what escapes is the point
        tally.escaped.append(f"{type(exc).__name__}: {exc} for {case!r}")
