"""``rigctl monitor --rerun``: every DBC message's signals and health in Rerun.

Entities: ``monitor/<MESSAGE>/<SIGNAL>`` (one scalar per valid frame, in the signal's DBC
unit) and ``monitor/<MESSAGE>/health`` (rate [Hz], age of the newest valid frame [ms],
frames that failed a check, at every table the terminal shows). Timelines: ``time`` since
the monitor started, ``tick`` the message's count of valid frames (health: the table's
count). One plot per message, its health beside it. Off the receive loop like the sinks:
records go through a :class:`TelemetryQueue`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import rerun as rr
import rerun.blueprint as rrb

from rigctl.telemetry.queue import TelemetryQueue
from rigctl.telemetry.rerun_link import RerunMode, StreamWriter, disable_analytics, open_stream

ROOT = "monitor"
HEALTH = ("rate [Hz]", "age [ms]", "failed checks")

# (entity, count, seconds since the start, values)
Sample = tuple[str, int, float, tuple[float, ...]]


def signal_path(message: str, signal: str) -> str:
    return f"{ROOT}/{message}/{signal}"


def health_path(message: str) -> str:
    return f"{ROOT}/{message}/health"


def layout(messages: Mapping[str, Sequence[str]]) -> rrb.Blueprint:
    """A row per message: its signals, and its health."""
    rows = [
        rrb.Horizontal(
            rrb.TimeSeriesView(
                name=f"{name}: signals",
                origin="/",
                contents=[signal_path(name, s) for s in signals],
            ),
            rrb.TimeSeriesView(
                name=f"{name}: rate, age, failed checks",
                origin="/",
                contents=[health_path(name)],
            ),
            column_shares=[3, 2],
            name=name,
        )
        for name, signals in messages.items()
    ]
    return rrb.Blueprint(rrb.Vertical(*rows), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"))  # fmt: skip


class _Writer(StreamWriter):
    def _take(self, item: Sample, dropped: Mapping[str, int]) -> None:
        path, count, t_s, values = item
        self._columns.add(path, count, t_s, values)


class MonitorView:
    """The monitor's Rerun stream: ``frame`` for each valid frame, ``health`` per table."""

    def __init__(
        self, mode: RerunMode, recording_id: str, messages: Mapping[str, Sequence[str]]
    ) -> None:
        disable_analytics()
        rec = open_stream(mode, recording_id, layout(messages))
        rec.send_recording_name(f"rigctl monitor ({recording_id})")
        for name in messages:
            rec.log(health_path(name), rr.SeriesLines(names=list(HEALTH)), static=True)
        writer = _Writer(rec, mode.flush_s)
        self._queue: TelemetryQueue[Sample] = TelemetryQueue(writer, name=f"rerun monitor {mode}")

    def frame(self, message: str, count: int, t_s: float, values: Mapping[str, float]) -> None:
        for signal, value in values.items():
            self._queue.put("frame", (signal_path(message, signal), count, t_s, (value,)))
        self._queue.wake()

    def health(self, message: str, count: int, t_s: float, rate_hz: float, age_ms: float,
               failed: int) -> None:  # fmt: skip
        self._queue.put("health", (health_path(message), count, t_s, (rate_hz, age_ms,
                                                                       float(failed))))  # fmt: skip

    def close(self) -> None:
        self._queue.close()
