"""``rigctl replay FILE.mcap``: a recorded run's samples through the controller again.

The scenario is rebuilt from the TOML texts in the recording's metadata; each recorded
tick's measured samples go through a fresh controller (the recorded one), built as the loop
builds it, with the references the scenario gives at k·T_s; the replayed tick message
(:func:`~rigctl.recording.schema.tick_message`: references, x̂, w, k_w, k_V, u_FB,
u_DC, u, the DBC-quantised commands, torque estimate, H) must equal the recorded one to
the last bit, and so must the SERVO_P_CMD / SERVO_M_CMD frames sent in that tick.

A run that left RUNNING and was re-armed continues with a new controller from the
recorded x̂ of its first tick, as the loop builds one. Ticks missing from the recording
(telemetry dropped under overload) end the replay there. A recording cut off by a kill is
replayed as far as it goes.

A capture of the bus instead (candump ``.log``, ``.blf``, ``.asc``, ``.csv``, ``.trc``,
read by python-can), with ``--scenario``: tick k's samples are the newest Δp, ω_M and
ω_P frames before its SERVO_P_CMD, and the commands the controller computes from them
must equal the SERVO_P_CMD / SERVO_M_CMD it sent, until its first heartbeat that is not
RUNNING. Bit-exact for a lockstep run (the rig's samples of tick k come before
RIG_STATUS(k)); in real time a sample that arrived while a tick computed cannot be told
from one it used, so a capture may diverge where the run did not.

Exit codes: 0 every value equal; 1 a divergence (the first one is reported: tick,
signal, both values); 2 a recording or configuration that cannot be replayed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.codec import load_database
from drivers.profile import SENSOR_ROLES, Profile, Quantisers, RoleCodec, SignalMap, shipped_profile
from rigctl import preflight
from rigctl.control.registry import Controller
from rigctl.control.tick import control_tick, scenario_controller
from rigctl.errors import writing
from rigctl.export import export_frames
from rigctl.names import X_HAT_NAMES, Measurements
from rigctl.params import ControllerParams, Scenario, load_controller
from rigctl.recording.provenance import git_revision
from rigctl.recording.reader import (
    Recording,
    RecordingError,
    read_recording,
    recorded_profile,
    recorded_scenario,
)
from rigctl.recording.schema import tick_message
from rigctl.telemetry.record import state_name

# the commands on the bus (their roles in the rig profile), against the replayed tick
# message's quantised commands
COMMANDS = (("u_p_v", "u_p_sent_v"), ("u_m_v", "u_m_sent_v"))


def _frame_label(profile: Profile, role: str) -> str:
    m = profile.role(role)
    return f"{m.message}.{m.signal} (frame)"


def _show(value: Any) -> str:
    return f"{value!r} ({value.hex()})" if isinstance(value, float) else repr(value)


def _same(a: Any, b: Any) -> bool:
    """Equal to the last bit: floats by their IEEE 754 bytes (so -0.0 != 0.0, NaN == NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


def _leaves(value: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(signal, value) of a tick message in its order: ``x_hat.alpha_p``, ``h[2][1]``."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, f"{path}.{key}" if path else key)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _leaves(item, f"{path}[{i}]")
    else:
        yield path, value


@dataclass(frozen=True)
class Divergence:
    tick: int
    signal: str
    recorded: Any
    replayed: Any
    more: int  # further values that differ in the same tick

    def __str__(self) -> str:
        more = f"; {self.more} more values differ in this tick" if self.more else ""
        return (
            f"tick {self.tick}, {self.signal}: recorded {_show(self.recorded)}, "
            f"replayed {_show(self.replayed)}{more}"
        )


@dataclass
class ReplayResult:
    recording: Path
    scenario: str
    mode: str
    ticks: int = 0  # replayed
    values: int = 0  # compared, from the tick messages
    frames: int = 0  # command frames compared
    segments: int = 0  # controllers built (1 + re-arms)
    divergence: Divergence | None = None
    unusable: str = ""  # why the replay could not go on
    notes: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return 1 if self.divergence else 2 if self.unusable else 0

    def report(self) -> str:
        head = f"replay of {self.recording} ({self.scenario}, {self.mode}): "
        if self.divergence:
            body = f"DIVERGED at {self.divergence} (after {self.ticks} equal ticks)"
        else:
            body = (
                f"{self.ticks} ticks bit-exact: {self.values} values and {self.frames} "
                f"command frames equal to the last bit"
            )
            if self.segments > 1:
                body += f", {self.segments - 1} re-arm(s)"
            if self.unusable:
                body += f"; then {self.unusable}"
        return "\n".join([head + body, *(f"  note: {n}" for n in self.notes)])


def _command_frames(rec: Recording, profile: Profile) -> dict[tuple[int, str], float]:
    """Per tick and command role, the first value sent, decoded by the profile (SI)."""
    db = profile.db
    maps: dict[int, list[SignalMap]] = {}
    for role, _ in COMMANDS:
        m = profile.role(role)
        maps.setdefault(db.get_message_by_name(m.message).frame_id, []).append(m)
    values: dict[tuple[int, str], float] = {}
    for f in rec.frames:
        if f.direction == "tx" and f.message.arbitration_id in maps:
            decoded = db.decode_message(f.message.arbitration_id, bytes(f.message.data),
                                        decode_choices=False)  # fmt: skip
            for m in maps[f.message.arbitration_id]:
                values.setdefault((f.tick, m.role), m.to_si(float(decoded[m.signal])))
    return values


def _controller(sc: Scenario, recorded: dict[str, Any], restart: bool) -> Controller:
    """As the loop builds it: at the start from the scenario; at a re-arm from x̂ then."""
    x_hat0 = np.array([recorded["x_hat"][n] for n in X_HAT_NAMES]) if restart else None
    return scenario_controller(sc, recorded["tick"], x_hat0)


def _step(
    ctl: Controller, sc: Scenario, recorded: dict[str, Any], quantisers: Quantisers
) -> dict[str, Any]:
    """One tick as the loop runs it, on the recorded samples; its tick message."""
    measured = Measurements(
        recorded["dp_pa"], recorded["omega_m_rad_per_s"], recorded["omega_p_rad_per_s"]
    )
    return tick_message(control_tick(ctl, sc, recorded["tick"], measured, quantisers))


def _notes(rec: Recording, controller_file: Path | None) -> list[str]:
    run = rec.meta("rigctl.run")
    notes = []
    if controller_file is not None:
        notes.append(f"controller weights from {controller_file}, not the recorded ones")
    if rec.cut_off:
        notes.append(f"the recording is cut off ({rec.cut_off}): replayed what it holds")
    if run.get("numpy") != np.__version__:
        notes.append(f"recorded with numpy {run.get('numpy')}, replayed with {np.__version__}")
    revision, dirty = git_revision()
    recorded_dirty = json.loads(run.get("git_dirty", "null"))
    if run.get("git_revision") != revision or recorded_dirty or dirty:
        changes = " with local changes"
        notes.append(
            f"recorded at revision {run.get('git_revision')}"
            f"{changes if recorded_dirty else ''}, replayed at {revision}"
            f"{changes if dirty else ''}"
        )
    return notes


def replay(
    rec: Recording, controller: ControllerParams | None = None, controller_file: Path | None = None
) -> ReplayResult:
    """Replay ``rec`` (optionally with other controller weights); see the module's docstring."""
    jog = rec.meta("rigctl.run").get("jog")
    if jog is not None:
        raise RecordingError(f"{rec.path}: a jog of {jog}: its commands came from the sequence, "
                             "not from a controller; nothing to replay (rigctl identify --from "
                             "fits its data)")  # fmt: skip
    sc = recorded_scenario(rec)
    if controller is not None:
        sc = dataclasses.replace(sc, controller=controller)
    run = rec.meta("rigctl.run")
    mode = run.get("mode", "?")
    result = ReplayResult(rec.path, sc.name, mode, notes=_notes(rec, controller_file))
    profile = recorded_profile(rec)
    quantisers = RoleCodec(profile).quantisers()
    commands = _command_frames(rec, profile)
    restarts = {s["tick"] for s in rec.states if state_name(s["new"]) == "RUNNING"}
    ctl: Controller | None = None
    previous: int | None = None
    for recorded in rec.ticks:
        k = recorded["tick"]
        if previous is None or k != previous + 1:
            if (previous is None and k != 0) or (previous is not None and k not in restarts):
                first = 0 if previous is None else previous + 1
                result.unusable = (
                    f"ticks {first}..{k - 1} are missing from the recording "
                    f"(telemetry dropped): cannot replay past tick {first}"
                )
                return result
            ctl = _controller(sc, recorded, restart=previous is not None)
            result.segments += 1
        assert ctl is not None
        previous = k
        replayed = _step(ctl, sc, recorded, quantisers)
        mine, theirs = dict(_leaves(replayed)), dict(_leaves(recorded))
        diffs = [(s, theirs.get(s), v) for s, v in mine.items() if not _same(theirs.get(s), v)]
        diffs += [(s, v, None) for s, v in theirs.items() if s not in mine]
        for role, key in COMMANDS:
            sent = commands.get((k, role))
            if sent is not None:
                result.frames += 1
                if not _same(sent, replayed[key]):
                    diffs.append((_frame_label(profile, role), sent, replayed[key]))
        result.values += len(mine)
        if diffs:
            signal, a, b = diffs[0]
            result.divergence = Divergence(k, signal, a, b, len(diffs) - 1)
            return result
        result.ticks += 1
    return result


def replay_capture(path: Path, sc: Scenario) -> ReplayResult:
    """Replay a bus capture against scenario ``sc``; see the module's docstring."""
    try:
        frames = list(can.LogReader(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise RecordingError(f"{path}: cannot read as a CAN capture: {exc}") from None
    db = load_database()
    by_id = {m.frame_id: m for m in db.messages}
    shipped = shipped_profile()  # a capture of the shipped layout
    names = [shipped.role(r).message for r in SENSOR_ROLES]
    sensors = {db.get_message_by_name(shipped.role(r).message).frame_id:
               (shipped.role(r).message, shipped.role(r).signal) for r in SENSOR_ROLES}  # fmt: skip
    commands = {shipped.role(r).message: (r, shipped.role(r).signal) for r, _ in COMMANDS}
    sync = db.get_message_by_name("LOCKSTEP_SYNC").frame_id
    mode = "lockstep" if any(m.arbitration_id == sync for m in frames) else "real time"
    result = ReplayResult(path, sc.name, f"capture, {mode}")
    newest: dict[str, float] = {}
    sent: dict[str, float] = {}
    ctl = scenario_controller(sc)
    for msg in frames:
        fid = msg.arbitration_id
        if fid not in by_id or msg.is_error_frame:
            continue
        values = db.decode_message(fid, bytes(msg.data), decode_choices=False)
        name = by_id[fid].name
        if fid in sensors:
            newest[sensors[fid][0]] = float(values[sensors[fid][1]])
        elif name in commands and commands[name][0] not in sent:
            role, sig = commands[name]
            sent[role] = float(values[sig])  # the shipped layout's signals are in SI units
            if role == "u_p_v":
                measured = Measurements(*(newest.get(n, math.nan) for n in names))
        elif name == "RIGCTL_HEARTBEAT":
            if state_name(int(values["HB_STATE"])) != "RUNNING":
                break
            k = int(values["HB_TICK"])
            if len(sent) < 2 or k != result.ticks:
                result.unusable = f"tick {result.ticks}: its commands or heartbeat are missing"
                return result
            tick = control_tick(ctl, sc, k, measured)
            for role, key in COMMANDS:
                result.frames += 1
                value = getattr(tick, key)
                if not _same(sent[role], value):
                    result.divergence = Divergence(k, _frame_label(shipped, role), sent[role],
                                                   value, 0)  # fmt: skip
                    return result
            result.ticks += 1
            sent = {}
    result.segments = 1
    return result


def run(args: argparse.Namespace) -> int:
    """The ``replay`` subcommand."""
    problems = preflight.outputs(args)
    capture = args.recording.suffix.lower() != ".mcap"
    sc = preflight.scenario(args.scenario, problems) if args.scenario else None
    if capture and args.scenario is None:
        problems.append(f"{args.recording}: a bus capture holds no scenario: give --scenario")
    if capture and args.export:
        problems.append("--export: a capture is already a frame log (rigctl export takes MCAP)")
    if problems:
        return preflight.refuse("rigctl replay", problems)
    try:
        weights = load_controller(args.weights) if args.weights else None
        if capture:
            assert sc is not None
            result = replay_capture(args.recording, sc if weights is None
                                    else dataclasses.replace(sc, controller=weights))  # fmt: skip
        else:
            rec = read_recording(args.recording)
            if args.export:
                with writing("--export", args.export):
                    n = export_frames(rec, args.export)
                print(f"rigctl replay: wrote {n} frames to {args.export}")
            result = replay(rec, weights, args.weights)
    except RecordingError as exc:
        print(f"rigctl replay: {exc}", file=sys.stderr)
        return 2
    print(result.report())
    if result.exit_code:
        problem = result.divergence or result.unusable
        print(f"rigctl replay: error: {problem}", file=sys.stderr)
    return result.exit_code


def register_replay(subparsers: argparse._SubParsersAction) -> None:
    """Add ``replay`` to a ``rigctl`` subparsers object (its func returns the exit code)."""
    p = subparsers.add_parser(
        "replay",
        help="replay a recording through the controller, bit for bit",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recording", type=Path,
                   help="an MCAP file from --record, or a capture (.log, .blf, ...)")  # fmt: skip
    p.add_argument("--scenario", type=Path,
                   help="the scenario a bus capture ran (an MCAP file holds its own)")  # fmt: skip
    p.add_argument(
        "--weights",
        type=Path,
        metavar="TOML",
        help="replay with these controller weights instead of the recorded ones",
    )
    p.add_argument(
        "--export",
        type=Path,
        metavar="FILE",
        help="also write the recorded frames as a python-can log (.asc, .log, ...)",
    )
    p.set_defaults(func=run)
