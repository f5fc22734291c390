"""Recording a run to MCAP: a :class:`~rigctl.telemetry.record.Sink` whose worker
thread writes the channels of :mod:`rigctl.recording.schema`.

Timestamps: in real time every message's log time is the wall clock (a frame's publish
time its bus timestamp). In lockstep and in ``rigctl sim``, which run in virtual time, the
log and publish time of every message is the scenario's clock, t = k·T_s of its tick,
counted from the run's start on the wall clock (``clock_origin_ns`` in the ``rigctl.run``
metadata), so that a viewer's timeline shows the scenario's 20 Hz; the wall clock stays
in the payloads (``wall_s``, a frame's ``bus_timestamp_s``).

A SIGKILL loses what followed the last closed chunk: the worker closes one and flushes the
file at its first wake-up ``flush_s`` (0.25 s) after the previous one, a wake-up being the
end of each tick (every 0.5 s without ticks). :func:`rigctl.recording.reader.read_recording`
reads such a cut-off file up to its last complete chunk.
"""

from __future__ import annotations

import base64
import datetime
import json
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import can
from cantools.database.errors import DecodeError
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from drivers.profile import Profile, shipped_profile
from rigctl.params import Scenario
from rigctl.recording.provenance import config_files, profile_files, run_metadata
from rigctl.recording.schema import (
    FRAME_SCHEMA,
    FRAME_TOPICS,
    LOG_SCHEMA,
    LOG_TOPIC,
    SCHEDULER_SCHEMA,
    SCHEDULER_TOPIC,
    SIGNALS_TOPIC,
    STATE_SCHEMA,
    STATE_TOPIC,
    TICK_SCHEMA,
    TICK_TOPIC,
    log_message,
    signals_schema,
    tick_message,
)
from rigctl.telemetry.queue import TelemetryQueue
from rigctl.telemetry.record import StateChange, TickRecord, state_name

Frame = tuple[str, can.Message, int, int]  # direction, frame, tick, wall clock (ns)


def _dumps(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


class _McapWriter:
    """The worker side: records to MCAP messages; a chunk closed at least every flush_s."""

    def __init__(
        self,
        stream: BinaryIO,
        scenario: Scenario,
        lockstep: bool,
        run_info: Mapping[str, str],
        flush_s: float,
        profile: Profile | None = None,
    ) -> None:
        self._stream = stream
        self._t_s_s = scenario.t_s_s
        self._lockstep = lockstep
        self._flush_s = flush_s
        self._origin_ns = time.time_ns()  # the scenario clock's t = 0 (lockstep, sim)
        profile = shipped_profile() if profile is None else profile
        self._db = profile.db  # the frames are decoded by the rig profile's DBC
        w = self._writer = Writer(stream, chunk_size=256 * 1024, compression=CompressionType.LZ4)
        w.start(profile="", library="rigctl")
        scenario_file, texts = config_files(scenario.source)
        w.add_metadata("rigctl.config", texts)
        profile_file, profile_texts = profile_files(profile)
        w.add_metadata("rigctl.profile", profile_texts)  # what replay decodes and quantises by
        clock = {"log_time": "scenario clock" if lockstep else "wall clock",
                 "clock_origin_ns": str(self._origin_ns), "profile_file": profile_file}  # fmt: skip
        run = run_metadata(scenario, scenario_file, lockstep, {**clock, **run_info})
        w.add_metadata("rigctl.run", run)
        schemas: dict[str, int] = {}

        def channel(topic: str, name: str, schema: bytes) -> int:
            if name not in schemas:
                schemas[name] = w.register_schema(name, SchemaEncoding.JSONSchema, schema)
            return w.register_channel(topic, MessageEncoding.JSON, schemas[name])

        self._frames = {
            d: channel(t, "rigctl.CanFrame", FRAME_SCHEMA) for d, t in FRAME_TOPICS.items()
        }
        self._signals = {
            m.frame_id: channel(
                SIGNALS_TOPIC.format(m.name), f"rigctl.signals.{m.name}", signals_schema(m)
            )
            for m in self._db.messages
        }
        self._tick_channel = channel(TICK_TOPIC, "rigctl.ControlTick", TICK_SCHEMA)
        self._sched_channel = channel(SCHEDULER_TOPIC, "rigctl.SchedulerTick", SCHEDULER_SCHEMA)
        self._state_channel = channel(STATE_TOPIC, "rigctl.StateChange", STATE_SCHEMA)
        self._log_channel = channel(LOG_TOPIC, "foxglove.Log", LOG_SCHEMA)
        self.counts: Counter[str] = Counter()
        self._flushed = time.monotonic()
        self._pending = False
        w.flush()  # the metadata is on disk before the first record

    def write(self, batch: list[Frame | TickRecord | StateChange], dropped: Mapping[str, int]):
        for item in batch:
            if isinstance(item, TickRecord):
                self._tick(item, sum(dropped.values()))
            elif isinstance(item, StateChange):
                self._state(item)
            else:
                self._frame(*item)
        self._pending = self._pending or bool(batch)
        if self._pending and time.monotonic() - self._flushed >= self._flush_s:
            self._writer.flush()  # closes the chunk: what a SIGKILL leaves is readable
            self._flushed, self._pending = time.monotonic(), False

    def _log_ns(self, tick: int, wall_ns: int) -> int:
        """A message's log time: on the scenario clock in virtual time, else ``wall_ns``."""
        return self._origin_ns + round(tick * self._t_s_s * 1e9) if self._lockstep else wall_ns

    def _add(self, channel: int, tick: int, wall_ns: int, message: Any,
             publish_ns: int | None = None) -> None:  # fmt: skip
        """One message of ``tick`` at its log time (published at ``publish_ns`` in real
        time, if given)."""
        log_ns = self._log_ns(tick, wall_ns)
        publish_ns = log_ns if publish_ns is None or self._lockstep else publish_ns
        self._writer.add_message(channel, log_ns, _dumps(message), publish_ns)

    def _decode(self, msg: can.Message) -> dict[str, Any] | None:
        if msg.arbitration_id not in self._signals or msg.is_extended_id or msg.is_error_frame:
            self.counts["frames_unknown"] += 1
            return None
        try:
            signals = self._db.decode_message(msg.arbitration_id, bytes(msg.data), False)
        except (DecodeError, ValueError):
            self.counts["frames_undecodable"] += 1
            return None
        return signals  # type: ignore[return-value]  # a plain message: signal -> number

    def _frame(self, direction: str, msg: can.Message, tick: int, wall_ns: int) -> None:
        signals = self._decode(msg)
        bus_ns = round(msg.timestamp * 1e9) if msg.timestamp else wall_ns
        self._add(
            self._frames[direction],
            tick,
            wall_ns,
            {
                "direction": direction,
                "tick": tick,
                "bus_timestamp_s": msg.timestamp,
                "arbitration_id": msg.arbitration_id,
                "is_extended_id": msg.is_extended_id,
                "is_error_frame": msg.is_error_frame,
                "dlc": msg.dlc,
                "data": base64.b64encode(bytes(msg.data)).decode(),
            },
            bus_ns,
        )
        self.counts[f"frames_{direction}"] += 1
        if signals is not None:
            message = {"direction": direction, "tick": tick, **signals}
            self._add(self._signals[msg.arbitration_id], tick, wall_ns, message, bus_ns)

    def _tick(self, r: TickRecord, dropped: int) -> None:
        wall_ns = round(r.wall_s * 1e9)
        k = r.control.tick
        self._add(self._tick_channel, k, wall_ns, tick_message(r.control))
        missed = not self._lockstep and r.lateness_s + r.compute_s > self._t_s_s
        self._add(
            self._sched_channel,
            k,
            wall_ns,
            {
                "tick": r.control.tick,
                "wall_s": r.wall_s,
                "lateness_s": r.lateness_s,
                "compute_s": r.compute_s,
                "deadline_missed": missed,
                "state": int(r.state),
                "state_name": state_name(r.state),
                "telemetry_dropped": dropped,
            },
        )
        self.counts["ticks"] += 1

    def _state(self, c: StateChange) -> None:
        wall_ns = round(c.wall_s * 1e9)
        self._add(
            self._state_channel,
            c.tick,
            wall_ns,
            {
                "tick": c.tick,
                "wall_s": c.wall_s,
                "old": int(c.old),
                "new": int(c.new),
                "old_name": state_name(c.old),
                "new_name": state_name(c.new),
                "cause": c.cause,
            },
        )
        self._add(self._log_channel, c.tick, wall_ns,
                  log_message(self._log_ns(c.tick, wall_ns), state_name(c.old),
                              state_name(c.new), c.cause))  # fmt: skip
        self.counts["state_changes"] += 1

    def close(self, dropped: Mapping[str, int]) -> None:
        try:
            self._writer.add_metadata(
                "rigctl.summary",
                {
                    **{k: str(v) for k, v in sorted(self.counts.items())},
                    "dropped": json.dumps(dict(dropped), sort_keys=True),
                    "closed_utc": datetime.datetime.now(datetime.UTC).isoformat(),
                },
            )
            self._writer.finish()
        finally:
            self._stream.close()


class McapSink:
    """A :class:`~rigctl.telemetry.record.Sink` recording a run to ``path`` (see the
    module's docstring for the channels); the file is complete after :meth:`close`."""

    def __init__(
        self,
        path: Path | str,
        scenario: Scenario,
        *,
        lockstep: bool = False,
        run_info: Mapping[str, str] | None = None,
        flush_s: float = 0.25,
        capacity: int = 1 << 16,
        profile: Profile | None = None,
    ) -> None:
        """``profile``: the rig profile the run speaks (the shipped layout by default): its
        DBC decodes the frames, and its files are recorded for replay."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(self.path, "wb")  # noqa: SIM115 (closed by the writer's close)
        try:
            writer = _McapWriter(stream, scenario, lockstep, run_info or {}, flush_s, profile)
        except BaseException:
            stream.close()
            raise
        self._queue: TelemetryQueue[Frame | TickRecord | StateChange] = TelemetryQueue(
            writer, name=f"mcap {self.path}", capacity=capacity
        )

    @property
    def dropped(self) -> Mapping[str, int]:
        return self._queue.dropped

    def frame(self, direction: str, msg: can.Message, tick: int) -> None:
        self._queue.put("frame", (direction, msg, tick, time.time_ns()))

    def tick(self, record: TickRecord | None) -> None:
        if record is None:  # a tick without a record (a safe stop): its frames still go
            self._queue.wake()
        else:
            self._queue.put("tick", record, wake=True)

    def state(self, change: StateChange) -> None:
        self._queue.put("state", change, wake=True, keep=True)

    def close(self) -> None:
        self._queue.close()
