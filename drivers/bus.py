"""A python-can bus from a one-line spec: ``socketcan:vcan0``, ``udp_multicast``, ``virtual:rig``.

``auto`` is the embedded default: the host's vcan0 where it exists, else python-can's
UDP multicast bus. UDP multicast is opened with hop limit 0 (no datagram leaves the host)
and only inside a network namespace that has loopback alone: joining a multicast group
sends membership reports out of every real interface, and nothing may leave the machine.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass
from pathlib import Path

import can

from rigctl.errors import RigctlError

UDP_GROUP = "239.74.163.2"  # python-can's IPv4 default group, routed to lo in our netns
INTERFACES = ("socketcan", "udp_multicast", "virtual")


class BusConfigError(RigctlError, ValueError):
    """The bus cannot be opened as asked; the message says why."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def parse_bus_spec(text: str) -> BusSpec:
    if text == "auto":
        return default_bus_spec()
    interface, _, channel = text.partition(":")
    if interface not in INTERFACES:
        raise BusConfigError(f"bus '{text}': interface must be one of {', '.join(INTERFACES)}")
    if interface == "udp_multicast":
        return BusSpec(interface, channel or UDP_GROUP)
    if not channel:
        raise BusConfigError(f"bus '{text}': give a channel, e.g. {interface}:vcan0")
    return BusSpec(interface, channel)


def default_bus_spec() -> BusSpec:
    if "vcan0" in network_interfaces():
        return BusSpec("socketcan", "vcan0")
    return BusSpec("udp_multicast", UDP_GROUP)


def network_interfaces() -> set[str]:
    """The interfaces of this process's network namespace."""
    return {name for _, name in socket.if_nameindex()}


def is_hardware(spec: BusSpec) -> bool:
    """A SocketCAN interface backed by a device (a CAN adapter), not vcan or a software bus."""
    return spec.interface == "socketcan" and Path(f"/sys/class/net/{spec.channel}/device").exists()


def in_private_netns() -> bool:
    return network_interfaces() == {"lo"}


def private_netns_argv(argv: list[str]) -> list[str]:
    """``argv`` run in a new network namespace with loopback alone, multicast routed to it.
    The namespace ends with the command; needs root (CAP_SYS_ADMIN)."""
    script = 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"'
    return ["unshare", "--net", "--", "sh", "-c", script, "rigctl-netns", *argv]


def open_bus(spec: BusSpec) -> can.BusABC:
    try:
        if spec.interface == "udp_multicast":
            if not in_private_netns():
                outside = sorted(network_interfaces() - {"lo"})
                raise BusConfigError(
                    f"bus {spec}: refusing UDP multicast with interfaces {outside} beside "
                    "loopback (group joins would leave the host); run it in a private network "
                    "namespace (rigctl demo makes one itself)"
                )
            return can.Bus(interface="udp_multicast", channel=spec.channel, hop_limit=0)
        return can.Bus(interface=spec.interface, channel=spec.channel)
    except (OSError, can.CanError) as exc:
        raise BusConfigError(f"bus {spec}: cannot open: {exc}") from exc
