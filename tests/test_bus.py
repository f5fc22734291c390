"""Bus specs, and the rule that UDP multicast only runs where nothing can leave the host."""

import pytest

from drivers.bus import (
    UDP_GROUP,
    BusConfigError,
    BusSpec,
    network_interfaces,
    open_bus,
    parse_bus_spec,
)


def test_parse_specs():
    assert parse_bus_spec("socketcan:vcan0") == BusSpec("socketcan", "vcan0")
    assert parse_bus_spec("udp_multicast") == BusSpec("udp_multicast", UDP_GROUP)
    assert parse_bus_spec("virtual:x") == BusSpec("virtual", "x")
    with pytest.raises(BusConfigError, match="interface must be one of"):
        parse_bus_spec("pcan:1")
    with pytest.raises(BusConfigError, match="give a channel"):
        parse_bus_spec("socketcan")


def test_auto_prefers_vcan0():
    expected = "socketcan" if "vcan0" in network_interfaces() else "udp_multicast"
    assert parse_bus_spec("auto").interface == expected


def test_udp_refused_beside_real_interfaces():
    if network_interfaces() == {"lo"}:
        pytest.fail("this test needs the host's own namespace (with a real interface)")
    with pytest.raises(BusConfigError, match="refusing UDP multicast"):
        open_bus(BusSpec("udp_multicast", UDP_GROUP))
