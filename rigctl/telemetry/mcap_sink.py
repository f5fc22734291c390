"""Complete recordings in MCAP: every frame, the decoded signals, every tick's internals.

Channels (JSON messages, each with a JSON Schema, so Foxglove and Rerun's MCAP import
read them):

- ``/can/rx``, ``/can/tx``: every CAN frame the runtime received or sent: raw bytes
  (base64), id, bus timestamp, and the loop tick it belongs to (received before, or sent
  during, that tick);
- ``/can/signals/<MESSAGE>``: the frame's signals as the DBC decodes them (CRC and alive
  counter included), for every frame id the DBC knows;
- ``/control/tick``: per tick, the controller's inputs (measured samples, references) and
  outputs (commands as computed and as sent, x̂, w, k_w, k_V, u_FB, u_DC, H): everything
  :mod:`rigctl.replay` reproduces bit for bit;
- ``/scheduler``: per tick, wake-up lateness, compute time, deadline miss, safety state,
  telemetry records dropped so far;
- ``/safety/state``: each safety state transition with its cause.

Metadata: ``rigctl.config`` (the scenario, base, rig and controller TOML texts by their
paths relative to one another), ``rigctl.run`` (git revision, versions, the resolved
configuration, the mode), and at close ``rigctl.summary`` (counts, drops). Every message's
log time is the wall clock (ns) at which the runtime handed it over.

A SIGKILL loses what followed the last closed chunk: the worker closes one and flushes the
file at its first wake-up ``flush_s`` (0.25 s) after the previous one, a wake-up being the
end of each tick (every 0.5 s without ticks). :func:`read_recording` reads such a cut-off
file up to its last complete chunk.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import json
import platform
import struct
import subprocess
import tempfile
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, BinaryIO

import can
import numpy as np
from cantools.database.errors import DecodeError
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from drivers.codec import load_database
from rigctl.control.tick import ControlTick
from rigctl.names import X_HAT_NAMES
from rigctl.params import Scenario, load_scenario, read_toml
from rigctl.telemetry.queue import TelemetryQueue
from rigctl.telemetry.record import StateChange, TickRecord
from rigctl.telemetry.sinks import state_name

TICK_TOPIC = "/control/tick"
SCHEDULER_TOPIC = "/scheduler"
STATE_TOPIC = "/safety/state"
FRAME_TOPICS = {"rx": "/can/rx", "tx": "/can/tx"}
SIGNALS_TOPIC = "/can/signals/{}"
ROOT = Path(__file__).resolve().parents[2]

_NUMBER = {"type": "number"}


def _schema(title: str, description: str, properties: dict[str, Any]) -> bytes:
    return json.dumps(
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "description": description,
            "type": "object",
            "properties": properties,
            "required": list(properties),
        }
    ).encode()


FRAME_SCHEMA = _schema(
    "rigctl.CanFrame",
    "A CAN frame as the runtime received or sent it",
    {
        "direction": {"type": "string", "enum": ["rx", "tx"]},
        "tick": {
            "type": "integer",
            "description": "the loop tick it was received before or sent in",
        },
        "bus_timestamp_s": {"type": "number", "description": "python-can's timestamp (0 if sent)"},
        "arbitration_id": {"type": "integer"},
        "is_extended_id": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
)

_ARRAY = {"type": "array", "items": _NUMBER}
TICK_SCHEMA = _schema(
    "rigctl.ControlTick",
    "One controller tick: inputs, internals, commands",
    {
        "tick": {"type": "integer"},
        "t_s": {"type": "number", "description": "k·T_s, the scenario's clock"},
        "tau_ref_nm": _NUMBER,
        "alpha_m_ref": _NUMBER,
        "omega_p_rad_per_s": {"type": "number", "description": "measured (DBC-quantised)"},
        "dp_pa": {"type": "number", "description": "measured"},
        "omega_m_rad_per_s": {"type": "number", "description": "measured"},
        "x_hat": {
            "type": "object",
            "description": "x̂(k), the estimate the laws used",
            "properties": dict.fromkeys(X_HAT_NAMES, _NUMBER),
        },
        "w_nm_s": {"type": "number", "description": "integral state, eq. (17)"},
        "k_w": {**_ARRAY, "description": "SDRE PI gain, eq. (24), on [α_P, Δp, w]"},
        "k_v": {**_ARRAY, "description": "[k_V1, k_V0], eq. (31)"},
        "u_fb_v": {"type": "number", "description": "eq. (25)"},
        "u_dc_v": {"type": "number", "description": "eq. (31)"},
        "u_p_v": {"type": "number", "description": "u_FB + u_DC, clipped, eq. (32)"},
        "u_m_v": {"type": "number", "description": "eq. (13), clipped"},
        "u_p_sent_v": {"type": "number", "description": "as on the bus (DBC-quantised)"},
        "u_m_sent_v": {"type": "number", "description": "as on the bus (DBC-quantised)"},
        "torque_est_nm": {"type": "number", "description": "f_c(α̂_M) Δp̂"},
        "h": {"type": "array", "items": _ARRAY, "description": "observer gain H (6×2), eq. (42)"},
    },
)

SCHEDULER_SCHEMA = _schema(
    "rigctl.SchedulerTick",
    "Timing and safety state of one tick",
    {
        "tick": {"type": "integer"},
        "wall_s": {"type": "number", "description": "time.time() at the tick's start"},
        "lateness_s": {"type": "number", "description": "wake-up after the deadline (lockstep: 0)"},
        "compute_s": {"type": "number", "description": "read -> write"},
        "deadline_missed": {"type": "boolean", "description": "real time: done after t_(k+1)"},
        "state": {"type": "integer"},
        "state_name": {"type": "string"},
        "telemetry_dropped": {"type": "integer", "description": "records this sink dropped so far"},
    },
)

STATE_SCHEMA = _schema(
    "rigctl.StateChange",
    "A safety state transition",
    {
        "tick": {"type": "integer"},
        "wall_s": _NUMBER,
        "old": {"type": "integer"},
        "new": {"type": "integer"},
        "old_name": {"type": "string"},
        "new_name": {"type": "string"},
        "cause": {"type": "string"},
    },
)


def _signals_schema(message: Any) -> bytes:
    props: dict[str, Any] = {
        "direction": {"type": "string", "enum": ["rx", "tx"]},
        "tick": {"type": "integer"},
    }
    for sig in message.signals:
        unit = f" [{sig.unit}]" if sig.unit else ""
        props[sig.name] = {"type": "number", "description": f"{sig.comment or sig.name}{unit}"}
    return _schema(f"rigctl.signals.{message.name}", message.comment or message.name, props)


def tick_message(c: ControlTick) -> dict[str, Any]:
    """The ``/control/tick`` message of a tick: its controller inputs and outputs only
    (no timing), so a replay of the same inputs must give the same message."""
    o, m = c.output, c.measured
    return {
        "tick": c.tick,
        "t_s": float(c.t_s),
        "tau_ref_nm": float(c.tau_ref_nm),
        "alpha_m_ref": float(c.alpha_m_ref),
        "omega_p_rad_per_s": float(m.omega_p_rad_per_s),
        "dp_pa": float(m.dp_pa),
        "omega_m_rad_per_s": float(m.omega_m_rad_per_s),
        "x_hat": dict(zip(X_HAT_NAMES, np.asarray(o.x_hat, dtype=float).tolist(), strict=True)),
        "w_nm_s": float(o.w_nm_s),
        "k_w": np.asarray(o.k_w, dtype=float).tolist(),
        "k_v": [float(v) for v in o.k_v],
        "u_fb_v": float(o.u_fb_v),
        "u_dc_v": float(o.u_dc_v),
        "u_p_v": float(o.u_p_v),
        "u_m_v": float(o.u_m_v),
        "u_p_sent_v": float(c.u_p_sent_v),
        "u_m_sent_v": float(c.u_m_sent_v),
        "torque_est_nm": float(o.torque_est_nm),
        "h": np.asarray(o.h, dtype=float).tolist(),
    }


# --------------------------------------------------------------------------- configuration


def config_files(scenario_path: Path) -> tuple[str, dict[str, str]]:
    """The files ``load_scenario(scenario_path)`` reads (the scenario, its ``base`` chain,
    the rig and controller files) as (the scenario's name, {name: text}), each named by
    its path relative to the directory that holds them all."""
    chain: list[Path] = []
    rig = controller = None
    path: Path | None = scenario_path
    while path is not None and path.resolve() not in {p.resolve() for p in chain}:
        chain.append(path)
        head = read_toml(path).get("scenario", {})
        rig, controller = rig or head.get("rig"), controller or head.get("controller")
        base = head.get("base")
        path = path.parent / base if isinstance(base, str) else None
    # relative to the top file, with load_scenario's defaults (a base's keys merge into it)
    top = scenario_path.parent
    files = [*chain, top / (rig or "../rig.toml"), top / (controller or "../controller.toml")]
    resolved = [p.resolve() for p in files]
    common = resolved[0].parent
    while not all(p.is_relative_to(common) for p in resolved):
        common = common.parent
    texts = {p.relative_to(common).as_posix(): p.read_text() for p in resolved}
    return resolved[0].relative_to(common).as_posix(), texts


def resolved_config(scenario: Scenario) -> str:
    """Every value of the scenario as loaded (all but its file path), as canonical JSON."""
    values = dataclasses.asdict(scenario)
    values.pop("source")
    return json.dumps(values, sort_keys=True, default=str)


def _git(*argv: str) -> str:
    done = subprocess.run(["git", "-C", str(ROOT), *argv], capture_output=True, text=True,
                          timeout=10, check=True)  # fmt: skip
    return done.stdout.strip()


def git_revision() -> tuple[str, bool | None]:
    """This checkout's commit and whether tracked files differ from it (None: unknown)."""
    try:
        return _git("rev-parse", "HEAD"), bool(_git("status", "--porcelain", "-uno"))
    except (OSError, subprocess.SubprocessError):
        return "unknown", None


def run_metadata(
    scenario: Scenario, scenario_file: str, lockstep: bool, extra: Mapping[str, str]
) -> dict[str, str]:
    """The ``rigctl.run`` metadata: what replay needs besides the TOML texts, and what a
    reader needs to trust it (revision, versions)."""
    revision, dirty = git_revision()
    return {
        "scenario_file": scenario_file,
        "scenario": scenario.name,
        "t_s_s": repr(scenario.t_s_s),
        "ticks": str(scenario.ticks),
        "lockstep": json.dumps(lockstep),
        "mode": "lockstep" if lockstep else "real time",
        "resolved_config": resolved_config(scenario),
        "git_revision": revision,
        "git_dirty": json.dumps(dirty),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(),
        **extra,
    }


# --------------------------------------------------------------------------- writing

Frame = tuple[str, can.Message, int]  # direction, frame, wall clock (ns) at hand-over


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
    ) -> None:
        self._stream = stream
        self._t_s_s = scenario.t_s_s
        self._lockstep = lockstep
        self._flush_s = flush_s
        self._db = load_database()
        w = self._writer = Writer(stream, chunk_size=256 * 1024, compression=CompressionType.LZ4)
        w.start(profile="", library="rigctl")
        scenario_file, texts = config_files(scenario.source)
        w.add_metadata("rigctl.config", texts)
        w.add_metadata("rigctl.run", run_metadata(scenario, scenario_file, lockstep, run_info))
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
                SIGNALS_TOPIC.format(m.name), f"rigctl.signals.{m.name}", _signals_schema(m)
            )
            for m in self._db.messages
        }
        self._tick_channel = channel(TICK_TOPIC, "rigctl.ControlTick", TICK_SCHEMA)
        self._sched_channel = channel(SCHEDULER_TOPIC, "rigctl.SchedulerTick", SCHEDULER_SCHEMA)
        self._state_channel = channel(STATE_TOPIC, "rigctl.StateChange", STATE_SCHEMA)
        self._next_tick = 0  # the tick the frames now arriving belong to
        self._heartbeat_id = self._db.get_message_by_name("RIGCTL_HEARTBEAT").frame_id
        self._sync_id = self._db.get_message_by_name("LOCKSTEP_SYNC").frame_id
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

    def _add(self, channel: int, wall_ns: int, message: Any, publish_ns: int | None = None):
        publish_ns = wall_ns if publish_ns is None else publish_ns
        self._writer.add_message(channel, wall_ns, _dumps(message), publish_ns)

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

    def _tick_of(self, direction: str, msg: can.Message, signals: dict[str, Any] | None) -> int:
        """The loop tick a frame belongs to, from the controller's heartbeat, which every tick
        sends (RUNNING or not) after its commands: frames after heartbeat k-1 were received
        before tick k or sent in it; a lockstep sync follows its tick's heartbeat."""
        if direction == "tx" and signals is not None:
            if msg.arbitration_id == self._heartbeat_id:
                self._next_tick = int(signals["HB_TICK"]) + 1
                return self._next_tick - 1
            if msg.arbitration_id == self._sync_id and signals["SYNC_TICK"] == self._next_tick - 1:
                return self._next_tick - 1
        return self._next_tick

    def _frame(self, direction: str, msg: can.Message, wall_ns: int) -> None:
        signals = self._decode(msg)
        tick = self._tick_of(direction, msg, signals)
        bus_ns = round(msg.timestamp * 1e9) if msg.timestamp else wall_ns
        self._add(
            self._frames[direction],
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
            self._add(self._signals[msg.arbitration_id], wall_ns, message, bus_ns)

    def _tick(self, r: TickRecord, dropped: int) -> None:
        wall_ns = round(r.wall_s * 1e9)
        self._add(self._tick_channel, wall_ns, tick_message(r.control))
        missed = not self._lockstep and r.lateness_s + r.compute_s > self._t_s_s
        self._add(
            self._sched_channel,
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
        self._add(
            self._state_channel,
            round(c.wall_s * 1e9),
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
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(self.path, "wb")  # noqa: SIM115 (closed by the writer's close)
        try:
            writer = _McapWriter(stream, scenario, lockstep, run_info or {}, flush_s)
        except BaseException:
            stream.close()
            raise
        self._queue: TelemetryQueue[Frame | TickRecord | StateChange] = TelemetryQueue(
            writer, name=f"mcap {self.path}", capacity=capacity
        )

    @property
    def dropped(self) -> Mapping[str, int]:
        return self._queue.dropped

    def frame(self, direction: str, msg: can.Message) -> None:
        self._queue.put("frame", (direction, msg, time.time_ns()))

    def tick(self, record: TickRecord | None) -> None:
        if record is None:  # a tick without a record (a safe stop): its frames still go
            self._queue.wake()
        else:
            self._queue.put("tick", record, wake=True)

    def state(self, change: StateChange) -> None:
        self._queue.put("state", change, wake=True, keep=True)

    def close(self) -> None:
        self._queue.close()


# --------------------------------------------------------------------------- reading


class RecordingError(ValueError):
    """A recording cannot be used as asked; the message names the file and what is wrong."""


@dataclass(frozen=True)
class RecordedFrame:
    log_time_ns: int
    direction: str
    tick: int
    message: can.Message  # with python-can's bus timestamp as recorded (0 if sent)


@dataclass
class Recording:
    """What :func:`read_recording` found, in file order."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    ticks: list[dict[str, Any]] = field(default_factory=list)
    scheduler: list[dict[str, Any]] = field(default_factory=list)
    states: list[dict[str, Any]] = field(default_factory=list)
    frames: list[RecordedFrame] = field(default_factory=list)
    complete: bool = False  # closed by its writer (summary and footer present)
    cut_off: str = ""  # why reading stopped early, if it did

    def meta(self, name: str) -> dict[str, str]:
        if name not in self.metadata:
            raise RecordingError(f"{self.path}: no '{name}' metadata: not a rigctl recording")
        return self.metadata[name]


def _frame(record: Message, payload: dict[str, Any]) -> RecordedFrame:
    msg = can.Message(
        timestamp=payload["bus_timestamp_s"],
        arbitration_id=payload["arbitration_id"],
        is_extended_id=payload["is_extended_id"],
        is_error_frame=payload["is_error_frame"],
        dlc=payload["dlc"],
        data=base64.b64decode(payload["data"]),
        is_rx=payload["direction"] == "rx",
    )
    return RecordedFrame(record.log_time, payload["direction"], payload["tick"], msg)


def read_recording(path: Path | str) -> Recording:
    """Read a recording sequentially, a cut-off one (no summary or footer, e.g. after a
    SIGKILL) up to its last complete chunk; raises RecordingError."""
    rec = Recording(Path(path))
    topics: dict[int, str] = {}
    take = {TICK_TOPIC: rec.ticks, SCHEDULER_TOPIC: rec.scheduler, STATE_TOPIC: rec.states}
    frame_topics = set(FRAME_TOPICS.values())
    try:
        stream = open(rec.path, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise RecordingError(f"{rec.path}: {exc.strerror}") from None
    with stream:
        if stream.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{rec.path}: not an MCAP file")
        stream.seek(0)
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id, "")
                    if topic in take:
                        take[topic].append(json.loads(record.data))
                    elif topic in frame_topics:
                        rec.frames.append(_frame(record, json.loads(record.data)))
                elif isinstance(record, Metadata):
                    rec.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    rec.complete = "rigctl.summary" in rec.metadata
        except (McapError, struct.error, ValueError, RuntimeError) as exc:
            # the end of a file cut off mid-record: an incomplete or undecompressible chunk
            rec.cut_off = f"at byte {stream.tell()}: {type(exc).__name__} {exc}".rstrip()
    if not rec.complete and not rec.cut_off:
        rec.cut_off = "no summary: the runtime did not close it"
    return rec


def _safe_name(path: Path, name: str) -> PurePosixPath:
    rel = PurePosixPath(name)
    if rel.is_absolute() or ".." in rel.parts or not rel.parts:
        raise RecordingError(f"{path}: config file name '{name}' leaves the recording's tree")
    return rel


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{where}.{key}".lstrip("."))
    return f"{where or 'value'}: recorded {b!r}, rebuilt {a!r}"


def recorded_scenario(rec: Recording) -> Scenario:
    """The scenario of the run, rebuilt by ``load_scenario`` from the recorded TOML texts
    (in a temporary directory, in their recorded layout) and checked against the run's
    resolved values."""
    run, files = rec.meta("rigctl.run"), rec.meta("rigctl.config")
    with tempfile.TemporaryDirectory(prefix="rigctl-replay-") as tmp:
        for name, text in files.items():
            target = Path(tmp, _safe_name(rec.path, name))
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
        scenario = load_scenario(Path(tmp, _safe_name(rec.path, run["scenario_file"])))
    # the controller may have been chosen by --controller, not by the files
    recorded_name = json.loads(run["resolved_config"]).get("controller_name", "full")
    scenario = dataclasses.replace(scenario, controller_name=recorded_name)
    rebuilt = resolved_config(scenario)
    if rebuilt != run["resolved_config"]:
        diff = _first_difference(json.loads(rebuilt), json.loads(run["resolved_config"]))
        raise RecordingError(
            f"{rec.path}: the recorded config files rebuild another scenario "
            f"than the run's ({diff})"
        )
    return scenario
