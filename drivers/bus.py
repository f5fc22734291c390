"""A python-can bus from a one-line spec: ``INTERFACE:CHANNEL[,KEY=VALUE...]``.

Any interface python-can has (``can.VALID_INTERFACES``), its keyword arguments after the
channel: ``socketcan:can0``, ``socketcan:can0,fd=true``, ``pcan:PCAN_USBBUS1,bitrate=500000``,
``kvaser:0,bitrate=500000``, ``vector:0,app_name=CANalyzer,bitrate=500000``,
``slcan:/dev/ttyACM0,bitrate=500000``, ``virtual:rig``, ``udp_multicast[:GROUP]``. A value
is a boolean (true/false), a number or else a string. ``can`` takes python-can's own
configuration (``can:SECTION`` one section of its file): the environment's CAN_INTERFACE,
CAN_CHANNEL, CAN_BITRATE and CAN_CONFIG, then /etc/can.conf, ~/.can or ~/.canrc.

``auto`` is the embedded default: the host's vcan0 where it exists, else python-can's
UDP multicast bus. UDP multicast is opened with hop limit 0 (no datagram leaves the host)
and only inside a network namespace that has loopback alone: joining a multicast group
sends membership reports out of every real interface, and nothing may leave the machine.
"""

from __future__ import annotations

import re
import socket
from dataclasses import dataclass
from pathlib import Path

import can
import can.util

from rigctl.errors import RigctlError

UDP_GROUP = "239.74.163.2"  # python-can's IPv4 default group, routed to lo in our netns
INTERFACES = tuple(sorted(can.VALID_INTERFACES))
SOFTWARE_BUSES = frozenset({"virtual", "udp_multicast"})  # no device behind them
CONFIG_SPEC = "can"  # python-can's own configuration
BUS_HELP = (
    "INTERFACE:CHANNEL[,KEY=VALUE...] of python-can (socketcan:vcan0, "
    "pcan:PCAN_USBBUS1,bitrate=500000, udp_multicast), can (python-can's "
    "configuration) or auto"
)  # the --bus option's help, wherever it is taken

Option = bool | int | float | str


class BusConfigError(RigctlError, ValueError):
    """The bus cannot be opened as asked; the message says why."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    options: tuple[tuple[str, Option], ...] = ()  # python-can's keyword arguments

    def __str__(self) -> str:
        extra = "".join(f",{k}={str(v).lower() if isinstance(v, bool) else v}"
                        for k, v in self.options)  # fmt: skip
        return f"{self.interface}:{self.channel}{extra}"


def _option(text: str, where: str) -> tuple[str, Option]:
    key, eq, raw = text.partition("=")
    key = key.strip()
    if not eq or not re.fullmatch(r"[a-z_][a-z0-9_]*", key):
        raise BusConfigError(f"bus '{where}': '{text}' is not KEY=VALUE (e.g. bitrate=500000)")
    raw = raw.strip()
    if raw.lower() in ("true", "false"):
        return key, raw.lower() == "true"
    for kind in (int, float):
        try:
            return key, kind(raw)
        except ValueError:
            pass
    return key, raw


def parse_bus_spec(text: str) -> BusSpec:
    """The spec of the module docstring; BusConfigError naming what is wrong."""
    if text == "auto":
        return default_bus_spec()
    head, *rest = text.split(",")
    interface, _, channel = head.partition(":")
    if interface == CONFIG_SPEC:
        if rest:
            raise BusConfigError(f"bus '{text}': python-can's configuration takes no options "
                                 "here; set them in its file or environment")  # fmt: skip
        return _configured(text, channel or None)
    if interface not in INTERFACES:
        raise BusConfigError(f"bus '{text}': interface must be one of {', '.join(INTERFACES)} "
                             f"(python-can's), '{CONFIG_SPEC}' or auto")  # fmt: skip
    options = dict(_option(item, text) for item in rest)
    if len(options) < len(rest):
        raise BusConfigError(f"bus '{text}': an option is given twice")
    if interface == "udp_multicast":
        if "hop_limit" in options:
            raise BusConfigError(f"bus '{text}': hop_limit is always 0 (no datagram may leave "
                                 "the host)")  # fmt: skip
        channel = channel or UDP_GROUP
    if not channel:
        raise BusConfigError(f"bus '{text}': give a channel, e.g. {interface}:vcan0")
    return BusSpec(interface, channel, tuple(options.items()))


def _configured(text: str, context: str | None) -> BusSpec:
    """python-can's configuration, as can.Bus() without arguments would resolve it."""
    where = "(read from CAN_INTERFACE, CAN_CHANNEL, CAN_CONFIG, /etc/can.conf, ~/.can, ~/.canrc)"
    try:
        config = can.util.load_config(context=context)
    except (can.CanError, ValueError, OSError) as exc:
        raise BusConfigError(f"bus '{text}': python-can's configuration: {exc} {where}") from exc
    interface, channel = config.pop("interface", None), config.pop("channel", None)
    if channel is None:
        raise BusConfigError(f"bus '{text}': python-can's configuration: no channel {where}")
    options = tuple(sorted((k, v) for k, v in config.items() if v is not None))
    return parse_bus_spec(str(BusSpec(str(interface), str(channel), options)))  # checked


def default_bus_spec() -> BusSpec:
    if "vcan0" in network_interfaces():
        return BusSpec("socketcan", "vcan0")
    return BusSpec("udp_multicast", UDP_GROUP)


def network_interfaces() -> set[str]:
    """The interfaces of this process's network namespace."""
    return {name for _, name in socket.if_nameindex()}


def is_hardware(spec: BusSpec) -> bool:
    """A CAN adapter: any interface but the software buses, and SocketCAN only where a
    device backs the interface (not vcan)."""
    if spec.interface == "socketcan":
        return Path(f"/sys/class/net/{spec.channel}/device").exists()
    return spec.interface not in SOFTWARE_BUSES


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
            return can.Bus(interface="udp_multicast", channel=spec.channel, hop_limit=0,
                           **dict(spec.options))  # fmt: skip
        return can.Bus(interface=spec.interface, channel=spec.channel, **dict(spec.options))
    except (OSError, ImportError, TypeError, ValueError, can.CanError) as exc:
        # a missing vendor library, an option the interface does not take, no device
        raise BusConfigError(f"bus {spec}: cannot open: {exc}") from exc
