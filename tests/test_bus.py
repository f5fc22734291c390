"""Bus specs, and the rule that UDP multicast only runs where nothing can leave the host."""

import re

import pytest

from drivers.bus import (
    UDP_GROUP,
    BusConfigError,
    BusSpec,
    is_hardware,
    network_interfaces,
    open_bus,
    parse_bus_spec,
)


def test_parse_specs():
    assert parse_bus_spec("socketcan:vcan0") == BusSpec("socketcan", "vcan0")
    assert parse_bus_spec("udp_multicast") == BusSpec("udp_multicast", UDP_GROUP)
    assert parse_bus_spec("virtual:x") == BusSpec("virtual", "x")
    with pytest.raises(
        BusConfigError,
        match=r"interface must be one of canalystii, .*, virtual \(python-can's\), 'can' or auto",
    ):
        parse_bus_spec("peak:1")
    with pytest.raises(BusConfigError, match="give a channel"):
        parse_bus_spec("socketcan")


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("pcan:PCAN_USBBUS1,bitrate=500000", BusSpec("pcan", "PCAN_USBBUS1", (("bitrate", 500000),))),
        ("kvaser:0,bitrate=500000", BusSpec("kvaser", "0", (("bitrate", 500000),))),
        ("vector:0,app_name=CANalyzer,bitrate=500000",
         BusSpec("vector", "0", (("app_name", "CANalyzer"), ("bitrate", 500000)))),
        ("slcan:/dev/ttyACM0,bitrate=500000", BusSpec("slcan", "/dev/ttyACM0", (("bitrate", 500000),))),
        ("socketcan:can0,fd=true,data_bitrate=2000000",
         BusSpec("socketcan", "can0", (("fd", True), ("data_bitrate", 2000000)))),
        ("virtual:x,preserve_timestamps=false,rx_queue_size=0.5",
         BusSpec("virtual", "x", (("preserve_timestamps", False), ("rx_queue_size", 0.5)))),
    ],
)  # fmt: skip
def test_any_python_can_interface_with_its_keyword_arguments(text, spec):
    assert parse_bus_spec(text) == spec
    assert parse_bus_spec(str(spec)) == spec  # the spec as recorded reads back


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("pcan:PCAN_USBBUS1,bitrate", "'bitrate' is not KEY=VALUE"),
        ("pcan:PCAN_USBBUS1,Bitrate=1", "'Bitrate=1' is not KEY=VALUE"),
        ("pcan:PCAN_USBBUS1,bitrate=1,bitrate=2", "an option is given twice"),
        ("udp_multicast:239.74.163.2,hop_limit=1", "hop_limit is always 0"),
        ("can,bitrate=1", "python-can's configuration takes no options here"),
    ],
)
def test_bad_options_name_what_is_wrong(text, message):
    with pytest.raises(BusConfigError, match=f"bus '{re.escape(text)}': {re.escape(message)}"):
        parse_bus_spec(text)


def test_can_takes_python_cans_own_configuration(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc of the machine's
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(
        BusConfigError, match=r"python-can's configuration: .*\(read from CAN_INTERFACE"
    ):
        parse_bus_spec("can")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    assert parse_bus_spec("can") == BusSpec("virtual", "from-env", (("bitrate", 250000),))
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = cfg\n"
                                     "[rig]\ninterface = virtual\nchannel = rig-cfg\nfd = true\n")  # fmt: skip
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
        monkeypatch.delenv(name)
    assert parse_bus_spec("can:rig") == BusSpec("virtual", "rig-cfg", (("fd", True),))
    bus = open_bus(parse_bus_spec("can"))
    try:
        assert bus.channel_info.startswith("Virtual bus channel cfg")
    finally:
        bus.shutdown()


def test_an_adapter_is_hardware_and_a_software_bus_is_not():
    for text in ("pcan:PCAN_USBBUS1", "kvaser:0", "slcan:/dev/ttyACM0", "socketcand:x"):
        assert is_hardware(parse_bus_spec(text)), text
    for text in ("virtual:x", "udp_multicast", "socketcan:vcan0"):
        assert not is_hardware(parse_bus_spec(text)), text


def test_an_adapter_that_cannot_open_is_one_line(monkeypatch):
    """Here no PCAN library (or no device): python-can's reason, no traceback."""
    with pytest.raises(
        BusConfigError, match=r"^bus pcan:PCAN_USBBUS1,bitrate=500000: cannot open: "
    ):
        open_bus(parse_bus_spec("pcan:PCAN_USBBUS1,bitrate=500000"))


def test_auto_prefers_vcan0():
    expected = "socketcan" if "vcan0" in network_interfaces() else "udp_multicast"
    assert parse_bus_spec("auto").interface == expected


def test_udp_refused_beside_real_interfaces():
    if network_interfaces() == {"lo"}:
        pytest.fail("this test needs the host's own namespace (with a real interface)")
    with pytest.raises(BusConfigError, match="refusing UDP multicast"):
        open_bus(BusSpec("udp_multicast", UDP_GROUP))
