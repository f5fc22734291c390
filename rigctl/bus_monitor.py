"""``rigctl monitor``: a read-only live view of every frame the rig's DBC knows.

Per message: its rate over the last second, the age of its newest valid frame, how many
frames failed a check (CRC, alive counter, DLC, a value out of its DBC range) and why the
last one did; per signal its newest value and unit. The monitor holds the bus through
:class:`ReadOnlyBus`, which has no ``send``: it cannot put a frame on the bus.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.bus import BUS_HELP
from drivers.codec import FrameCodec, FrameError
from rigctl import preflight

if TYPE_CHECKING:
    import can

RATE_WINDOW_S = 1.0


class ReadOnlyBus:
    """A python-can bus with receive and shutdown only: the monitor's handle."""

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()


@dataclass
class MessageStats:
    name: str
    frame_id: int
    unit_of: dict[str, str]
    values: dict[str, float] = field(default_factory=dict)
    times: deque[float] = field(default_factory=deque)  # valid frames in the rate window
    errors: int = 0
    last_error: str = ""
    last_s: float | None = None  # the newest valid frame's reception time


class BusWatch:
    """Frames in, a table out; no I/O (``take`` with the reception time, ``rows`` at a
    time on the same clock)."""

    def __init__(self, codec: FrameCodec | None = None) -> None:
        self.codec = FrameCodec() if codec is None else codec
        self.messages = {
            m.frame_id: MessageStats(m.name, m.frame_id, {s.name: s.unit or "" for s in m.signals})
            for m in self.codec.db.messages
        }
        self.unknown = 0  # frames with an id the DBC does not know

    def take(self, msg: can.Message, now_s: float) -> None:
        stats = self.messages.get(msg.arbitration_id)
        if stats is None:
            self.unknown += 1
            return
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            stats.errors += 1
            stats.last_error = exc.reason
            return
        stats.values.update(frame.values)
        stats.last_s = now_s
        stats.times.append(now_s)
        while stats.times and stats.times[0] < now_s - RATE_WINDOW_S:
            stats.times.popleft()

    def rows(self, now_s: float) -> list[tuple[str, ...]]:
        """message, id, rate [Hz], age [ms], errors (the last), then its signals."""
        out = []
        for s in self.messages.values():
            rate = sum(t >= now_s - RATE_WINDOW_S for t in s.times) / RATE_WINDOW_S
            age = "-" if s.last_s is None else f"{1e3 * (now_s - s.last_s):.0f}"
            errors = f"{s.errors}" + (f" ({s.last_error})" if s.errors else "")
            signals = "  ".join(f"{k} {v:g} {s.unit_of[k]}".rstrip() for k, v in s.values.items())
            out.append((s.name, f"0x{s.frame_id:03X}", f"{rate:.0f}", age, errors, signals))
        return out

    def table(self, now_s: float) -> str:
        head = ("message", "id", "Hz", "age ms", "bad", "signals")
        rows = [head, *self.rows(now_s)]
        widths = [max(len(r[i]) for r in rows) for i in range(len(head) - 1)]
        lines = ["  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1]
                 for r in rows]  # fmt: skip
        return "\n".join([*lines, f"unknown ids: {self.unknown}"])


def watch(
    bus: ReadOnlyBus,
    duration_s: float | None,
    every_s: float,
    show: Callable[[str], None],
    clock: Callable[[], float] = time.monotonic,
) -> BusWatch:
    """Receive until ``duration_s`` (None: until Ctrl-C), showing the table every
    ``every_s``; returns the watch."""
    w = BusWatch()
    start = clock()
    next_show = start + every_s
    while duration_s is None or clock() - start < duration_s:
        msg = bus.recv(timeout=max(0.0, min(next_show - clock(), 0.1)))
        if msg is not None:
            w.take(msg, clock())
        if clock() >= next_show:
            show(w.table(clock()))
            next_show += every_s
    return w


def run(args: argparse.Namespace) -> int:
    """The ``monitor`` subcommand."""
    from drivers.bus import BusConfigError, open_bus

    problems: list[str] = []
    spec = preflight.bus(args.bus, problems)
    if spec is None or problems:
        return preflight.refuse("rigctl monitor", problems)
    try:
        bus = ReadOnlyBus(open_bus(spec))
    except BusConfigError as exc:
        return preflight.refuse("rigctl monitor", [str(exc)])
    tty = sys.stdout.isatty()

    def show(table: str) -> None:
        print(("\x1b[H\x1b[2J" if tty else "") + table + ("" if tty else "\n"), flush=True)

    print(f"rigctl monitor: on {spec}, read only (nothing is sent)", flush=True)
    try:
        w = watch(bus, args.duration, args.every, show)
    except KeyboardInterrupt:
        w = None
    finally:
        bus.shutdown()
    if w is not None:
        print(w.table(time.monotonic()))
    return 0


def register_monitor(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("monitor", help="watch the rig's frames, read only",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--bus", default="auto", help=BUS_HELP)
    p.add_argument("--duration", type=preflight.seconds(0.0, 86400.0),
                   help="s to watch (default: until Ctrl-C)")  # fmt: skip
    p.add_argument("--every", type=preflight.seconds(0.05, 60.0), default=0.5,
                   help="s between tables (default 0.5)")  # fmt: skip
    p.set_defaults(func=run)
