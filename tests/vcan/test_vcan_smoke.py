"""vcan0 is a real SocketCAN vcan interface that frames cross.

Run them where vcan0 exists, e.g. `scripts/vcan-run -- python -m pytest -m vcan tests/vcan`.
They fail, not skip, when vcan0 is missing: a CI run without CAN must not pass silently.
"""

import socket
import struct
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
ARPHRD_CAN = 280
IFF_UP = 0x1
# struct can_frame: 32-bit id, 8-bit length, 3 bytes of padding, 8 data bytes.
CAN_FRAME = struct.Struct("=IB3x8s")
RECEIVE_TIMEOUT = 5.0  # seconds; generous because the QEMU guest runs Python ~20x slower


def require_vcan0():
    sysfs = Path("/sys/class/net") / CHANNEL
    assert sysfs.exists(), f"no {CHANNEL} here: run the tests through scripts/vcan-run"
    return sysfs


def raw_socket():
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.settimeout(RECEIVE_TIMEOUT)
    sock.bind((CHANNEL,))
    return sock


def test_vcan0_is_an_up_can_interface():
    sysfs = require_vcan0()
    assert int((sysfs / "type").read_text()) == ARPHRD_CAN
    assert int((sysfs / "flags").read_text(), 16) & IFF_UP


def test_raw_socket_frame_reaches_another_socket():
    require_vcan0()
    with raw_socket() as receiver, raw_socket() as sender:
        sender.send(CAN_FRAME.pack(0x123, 3, b"\x01\x02\x03"))
        can_id, length, data = CAN_FRAME.unpack(receiver.recv(CAN_FRAME.size))
    assert (can_id, data[:length]) == (0x123, b"\x01\x02\x03")


def test_python_can_bus_frame_reaches_another_bus():
    require_vcan0()
    import can  # here, not at the top: a missing python-can fails this test only

    sent = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=[1, 2, 3, 4])
    with (
        can.Bus(interface="socketcan", channel=CHANNEL) as receiver,
        can.Bus(interface="socketcan", channel=CHANNEL) as sender,
    ):
        sender.send(sent)
        got = receiver.recv(timeout=RECEIVE_TIMEOUT)
    assert got is not None, "no frame received"
    assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (
        0x1ABCDE,
        True,
        b"\1\2\3\4",
    )


def test_python_can_periodic_send_uses_the_broadcast_manager():
    # python-can's socketcan send_periodic is a CAN_BCM socket: this checks can_bcm works.
    require_vcan0()
    import can

    with (
        can.Bus(interface="socketcan", channel=CHANNEL) as receiver,
        can.Bus(interface="socketcan", channel=CHANNEL) as sender,
    ):
        task = sender.send_periodic(
            can.Message(arbitration_id=0x321, is_extended_id=False, data=[9]), period=0.01
        )
        deadline = time.monotonic() + RECEIVE_TIMEOUT
        ids = []
        while len(ids) < 3 and time.monotonic() < deadline:
            message = receiver.recv(timeout=RECEIVE_TIMEOUT)
            if message is not None:
                ids.append(message.arbitration_id)
        task.stop()
    assert ids == [0x321] * 3
