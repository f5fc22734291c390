"""Reading a recording back: its frames, ticks, scheduler records, state changes and
metadata, and the scenario it ran, rebuilt from the recorded TOML texts."""

from __future__ import annotations

import base64
import dataclasses
import json
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import can
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from drivers.profile import Profile, ProfileError, load_profile, shipped_profile
from rigctl.errors import RigctlError
from rigctl.params import Scenario, load_scenario
from rigctl.recording.provenance import resolved_config
from rigctl.recording.schema import FRAME_TOPICS, SCHEDULER_TOPIC, STATE_TOPIC, TICK_TOPIC


class RecordingError(RigctlError, ValueError):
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


def _written_out(rec: Recording, files: dict[str, str], tmp: str) -> None:
    """The recorded files in ``tmp``, in their recorded layout."""
    for name, text in files.items():
        target = Path(tmp, _safe_name(rec.path, name))
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)


def recorded_profile(rec: Recording) -> Profile:
    """The rig profile the run spoke, rebuilt from its recorded TOML and DBC texts; the
    shipped layout for a recording that holds none (made before profiles were recorded)."""
    if "rigctl.profile" not in rec.metadata:
        return shipped_profile()
    name = rec.meta("rigctl.run").get("profile_file", "")
    with tempfile.TemporaryDirectory(prefix="rigctl-replay-") as tmp:
        _written_out(rec, rec.meta("rigctl.profile"), tmp)
        try:
            profile = load_profile(Path(tmp, _safe_name(rec.path, name)))
        except ProfileError as exc:
            raise RecordingError(f"{rec.path}: the recorded rig profile: {exc}") from None
    return dataclasses.replace(profile, source=Path(name), dbc=Path(profile.dbc.name))


def recorded_period_s(rec: Recording) -> float:
    """The run's tick T_s as it ran, from its resolved values: any run's, a jog's among them
    (whose scenario, the sequence's, the recorded config files alone do not rebuild)."""
    try:
        return float(json.loads(rec.meta("rigctl.run")["resolved_config"])["t_s_s"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{rec.path}: rigctl.run: no resolved t_s_s ({exc!r})") from exc


def recorded_scenario(rec: Recording) -> Scenario:
    """The scenario of the run, rebuilt by ``load_scenario`` from the recorded TOML texts
    (in a temporary directory, in their recorded layout) and checked against the run's
    resolved values."""
    run, files = rec.meta("rigctl.run"), rec.meta("rigctl.config")
    with tempfile.TemporaryDirectory(prefix="rigctl-replay-") as tmp:
        _written_out(rec, files, tmp)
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
