"""``rigctl export RECORDING --to FILE``: a recording's CAN frames as a log that the
field's tools read: candump ``.log``, Vector ``.asc`` and ``.blf``, ``.csv``, PEAK
``.trc``, and ASAM MDF4 ``.mf4`` (python-can's writers; MDF4 through asammdf, the extra
``rigctl[mf4]``). Each frame keeps its direction and its log time (the wall clock in real
time, the scenario's clock in lockstep and sim) on the recorded channel.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import can

from drivers.bus import BusConfigError, parse_bus_spec
from rigctl import preflight
from rigctl.errors import writing
from rigctl.recording.reader import Recording, RecordingError, read_recording


def recorded_channel(rec: Recording) -> str:
    """The channel the frames went over: the recorded --bus spec's (``vcan0`` of
    ``socketcan:vcan0``), ``sim`` for rigctl sim's in-memory bus."""
    bus = rec.metadata.get("rigctl.run", {}).get("bus")
    if not bus:
        return "sim"
    try:
        return parse_bus_spec(bus).channel
    except BusConfigError:  # an interface this python-can does not have: the text as is
        return bus


def export_frames(rec: Recording, path: Path) -> int:
    """Every recorded frame into a python-can log of ``path``'s format, stamped with its
    log time on the recorded channel; returns the count."""
    with can.Logger(path) as writer:
        channel = recorded_channel(rec)
        for f in rec.frames:
            m = f.message
            writer.on_message_received(
                can.Message(
                    timestamp=f.log_time_ns / 1e9,
                    channel=channel,
                    arbitration_id=m.arbitration_id,
                    is_extended_id=m.is_extended_id,
                    is_error_frame=m.is_error_frame,
                    dlc=m.dlc,
                    data=m.data,
                    is_rx=f.direction == "rx",
                )
            )
    return len(rec.frames)


def run(args: argparse.Namespace) -> int:
    """The ``export`` subcommand."""
    problems = preflight.outputs(args)
    if problems:
        return preflight.refuse("rigctl export", problems)
    try:
        rec = read_recording(args.recording)
    except RecordingError as exc:
        print(f"rigctl export: {exc}", file=sys.stderr)
        return 2
    with writing("--to", args.to):
        n = export_frames(rec, args.to)
    print(f"rigctl export: wrote {n} frames to {args.to}")
    return 0


def register_export(subparsers: argparse._SubParsersAction) -> None:
    """Add ``export`` to a ``rigctl`` subparsers object (its func returns the exit code)."""
    p = subparsers.add_parser(
        "export",
        help="write a recording's CAN frames as .log, .asc, .blf, .csv, .trc or .mf4",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recording", type=Path, help="an MCAP file from --record")
    formats = ", ".join(preflight.FRAME_LOG_FORMATS)
    p.add_argument("--to", type=Path, required=True, metavar="FILE",
                   help=f"the log to write; its suffix picks the format: {formats}")  # fmt: skip
    p.set_defaults(func=run)
