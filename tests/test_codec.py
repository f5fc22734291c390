"""Frames: every check of the decoder rejects what it should and keeps what it should."""

import can
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from drivers.codec import FrameCodec, FrameError, profile2_crc


@pytest.fixture
def tx():
    return FrameCodec()


@pytest.fixture
def rx():
    return FrameCodec()


def test_round_trip_and_counter(tx, rx):
    for k in range(40):
        frame = rx.decode(tx.encode("DP_SENSOR", {"DP_PA": 1.0e6 * k}))
        assert frame.values == {"DP_PA": 1.0e6 * k}
        assert frame.counter == k % 15


def test_values_saturate_at_the_dbc_range(tx, rx):
    assert rx.decode(tx.encode("SERVO_P_CMD", {"U_P_V": 12.0})).values["U_P_V"] == 10.0
    assert rx.decode(tx.encode("SERVO_P_CMD", {"U_P_V": -12.0})).values["U_P_V"] == -10.0


def corrupt(msg, **change):
    fields = {"arbitration_id": msg.arbitration_id, "data": bytearray(msg.data),
              "is_extended_id": False} | change  # fmt: skip
    return can.Message(**fields)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda m: corrupt(m, data=m.data[:7]), "DLC 7, expected 8"),
        (lambda m: corrupt(m, data=bytes([m.data[0] ^ 0x01]) + m.data[1:]), "CRC mismatch"),
        (
            lambda m: corrupt(m, data=m.data[:3] + bytes([m.data[3] ^ 0x40]) + m.data[4:]),
            "CRC mismatch",
        ),
        (lambda m: corrupt(m, arbitration_id=0x123), "unknown frame id"),
        (lambda m: corrupt(m, is_extended_id=True), "unknown frame id"),
    ],
)
def test_invalid_frames_are_rejected(tx, rx, mutate, reason):
    with pytest.raises(FrameError, match=reason) as err:
        rx.decode(mutate(tx.encode("DP_SENSOR", {"DP_PA": 2.0e7})))
    assert str(err.value).startswith("frame 0x")


def test_repeated_counter_is_rejected(tx, rx):
    msg = tx.encode("OMEGA_M_SENSOR", {"OMEGA_M_RAD_PER_S": 50.0})
    rx.decode(msg)
    with pytest.raises(FrameError, match="0x101: alive counter 0 repeated"):
        rx.decode(msg)


def test_frames_of_one_message_are_not_valid_as_another(tx, rx):
    """The E2E data id differs per message: a payload under another id fails its CRC."""
    msg = tx.encode("SERVO_P_CMD", {"U_P_V": 3.0})
    with pytest.raises(FrameError, match="CRC mismatch"):
        rx.decode(corrupt(msg, arbitration_id=rx.frame_id("SERVO_M_CMD")))


def test_the_heartbeat_value_tables_are_the_runtimes_states_and_causes():
    from rigctl.runtime.safety import Cause, SafetyState

    hb = FrameCodec().db.get_message_by_name("RIGCTL_HEARTBEAT")
    for signal, enum in (("HB_STATE", SafetyState), ("HB_FAULT", Cause)):
        choices = {int(v): str(n) for v, n in hb.get_signal_by_name(signal).choices.items()}
        assert choices == {m.value: m.name for m in enum}


def test_alive_counter_jumps_and_foreign_repeats_are_sequence_breaks():
    ours, theirs, rx = FrameCodec(), FrameCodec(), FrameCodec()
    rx.decode(ours.encode("DP_SENSOR", {"DP_PA": 1e5}))
    ours.encode("DP_SENSOR", {"DP_PA": 1e5})  # one frame lost: tolerated
    rx.decode(ours.encode("DP_SENSOR", {"DP_PA": 1e5}))
    for _ in range(2):
        ours.encode("DP_SENSOR", {"DP_PA": 1e5})  # two lost: a break, then in step again
    with pytest.raises(FrameError, match="alive counter 5 after 2") as err:
        rx.decode(ours.encode("DP_SENSOR", {"DP_PA": 1e5}))
    assert err.value.sequence
    rx.decode(ours.encode("DP_SENSOR", {"DP_PA": 1e5}))
    for _ in range(6):
        theirs.encode("DP_SENSOR", {"DP_PA": 2e5})
    with pytest.raises(FrameError, match="alive counter 6 repeated with other data") as err:
        rx.decode(theirs.encode("DP_SENSOR", {"DP_PA": 2e5}))  # counter 6 again, other data
    assert err.value.sequence
    frozen = ours.encode("DP_SENSOR", {"DP_PA": 1e5})
    rx.decode(frozen)
    with pytest.raises(FrameError, match=r"alive counter 7 repeated$") as err:
        rx.decode(frozen)  # the same frame again: a frozen sender, not a second one
    assert not err.value.sequence


@given(payload=st.binary(min_size=2, max_size=64), data_id=st.integers(0, 255))
def test_the_e2e_crc_is_cantools_profile_2(payload, data_id):
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


@given(data=st.data())
def test_every_frame_is_the_bytes_of_cantools_strict_encoding_and_its_crc(data):
    """The codec encodes without cantools' range check (its values are clipped first) and
    with its own CRC call: the bytes are those of the checked encoding with cantools' CRC."""
    tx = FrameCodec()
    msg = data.draw(st.sampled_from(tx.db.messages))
    lay = tx._by_name[msg.name]
    values = {
        s.name: data.draw(st.floats(float(s.minimum), float(s.maximum)), label=s.name)
        for s in lay.payload
    }
    frame = tx.encode(msg.name, values)
    signals = values | {lay.crc: 0, lay.counter: 0}  # in range: the clip leaves them
    expected = bytearray(msg.encode(signals, strict=True))
    expected[0] = compute_profile2_crc(bytes(expected), lay.data_id)
    assert bytes(frame.data) == bytes(expected)
    assert FrameCodec().decode(frame).values.keys() == values.keys()
