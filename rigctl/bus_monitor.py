"""``rigctl monitor``: a read-only live view of every frame the rig's DBC knows.

Per message: its rate over the last second, the age of its newest valid frame, how many
frames failed a check (CRC, alive counter, DLC, a value out of its DBC range) and why the
last one did; per signal its newest value and unit. The monitor holds the bus through
:class:`ReadOnlyBus`, which has no ``send``: it cannot put a frame on the bus. With
``--rerun`` the same goes to Rerun: every valid frame's signals, and each table's rates,
ages and failed checks (rigctl.telemetry.rerun_monitor).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus import BUS_HELP
from drivers.codec import FrameCodec, FrameError
from rigctl import interrupt, preflight
from rigctl.errors import RigctlError
from rigctl.telemetry.rerun_options import add_rerun_arguments

if TYPE_CHECKING:
    import can

    from rigctl.telemetry.rerun_monitor import MonitorView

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
    valid: int = 0  # valid frames so far

    def rate_hz(self, now_s: float) -> float:
        return sum(t >= now_s - RATE_WINDOW_S for t in self.times) / RATE_WINDOW_S

    def age_ms(self, now_s: float) -> float:
        return math.nan if self.last_s is None else 1e3 * (now_s - self.last_s)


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

    def take(self, msg: can.Message, now_s: float) -> MessageStats | None:
        """Count the frame; its message's statistics if it was valid, else None."""
        stats = self.messages.get(msg.arbitration_id)
        if stats is None:
            self.unknown += 1
            return None
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            stats.errors += 1
            stats.last_error = exc.reason
            return None
        stats.values.update(frame.values)
        stats.last_s = now_s
        stats.valid += 1
        stats.times.append(now_s)
        while stats.times and stats.times[0] < now_s - RATE_WINDOW_S:
            stats.times.popleft()
        return stats

    def rows(self, now_s: float) -> list[tuple[str, ...]]:
        """message, id, rate [Hz], age [ms], errors (the last), then its signals."""
        out = []
        for s in self.messages.values():
            rate, age_ms = s.rate_hz(now_s), s.age_ms(now_s)
            age = "-" if math.isnan(age_ms) else f"{age_ms:.0f}"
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
    view: MonitorView | None = None,
    codec: FrameCodec | None = None,
) -> BusWatch:
    """Receive until ``duration_s`` (None: until Ctrl-C), showing the table every
    ``every_s`` (and, with a ``view``, each valid frame and each table's figures in
    Rerun); returns the watch."""
    w = BusWatch(codec)
    start = clock()
    next_show = start + every_s
    tables = 0
    while duration_s is None or clock() - start < duration_s:
        msg = bus.recv(timeout=max(0.0, min(next_show - clock(), 0.1)))
        if msg is not None:
            now = clock()
            stats = w.take(msg, now)
            if stats is not None and view is not None:
                view.frame(stats.name, stats.valid, now - start, stats.values)
        if clock() >= next_show:
            now = clock()
            show(w.table(now))
            tables += 1
            for s in w.messages.values() if view is not None else ():
                view.health(s.name, tables, now - start, s.rate_hz(now), s.age_ms(now), s.errors)
            next_show += every_s
    return w


def run(args: argparse.Namespace) -> int:
    """The ``monitor`` subcommand."""
    from drivers.bus import BusConfigError, open_bus

    problems = preflight.outputs(args)  # --rerun save:FILE.rrd among them
    spec = preflight.bus(args.bus, problems)
    roles = preflight.role_codec(args.profile, None, problems)
    if spec is None or roles is None or problems:
        return preflight.refuse("rigctl monitor", problems)
    view = None
    if args.rerun:
        from rigctl.telemetry.rerun_link import parse_rerun_mode
        from rigctl.telemetry.rerun_monitor import MonitorView

        names = roles.codec.payload_signals()
        try:
            view = MonitorView(parse_rerun_mode(args.rerun), args.rerun_recording_id, names)
        except (RigctlError, OSError) as exc:
            return preflight.refuse("rigctl monitor", [f"--rerun {args.rerun}: {exc}"])
    try:
        bus = ReadOnlyBus(open_bus(spec))
    except BusConfigError as exc:
        if view is not None:
            view.close()
        return preflight.refuse("rigctl monitor", [str(exc)])
    tty = sys.stdout.isatty()

    def show(table: str) -> None:
        print(("\x1b[H\x1b[2J" if tty else "") + table + ("" if tty else "\n"), flush=True)

    print(f"rigctl monitor: on {spec}, read only (nothing is sent)", flush=True)
    w = None
    try:
        with interrupt.ends_the_block():
            w = watch(bus, args.duration, args.every, show, view=view, codec=roles.codec)
    finally:
        bus.shutdown()
        if view is not None:
            view.close()
    if w is not None:
        print(w.table(time.monotonic()))
    return 0


def register_monitor(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("monitor", help="watch the rig's frames, read only",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--bus", default="auto", help=BUS_HELP)
    p.add_argument("--profile", type=Path, metavar="TOML",
                   help="the frame layout to decode (configs/profiles/*.toml; default: the "
                        "shipped hst_e2e.toml)")  # fmt: skip
    p.add_argument("--duration", type=preflight.seconds(0.0, 86400.0),
                   help="s to watch (default: until Ctrl-C)")  # fmt: skip
    p.add_argument("--every", type=preflight.seconds(0.05, 60.0), default=0.5,
                   help="s between tables (default 0.5)")  # fmt: skip
    add_rerun_arguments(p)
    p.set_defaults(func=run)
