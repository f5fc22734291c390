"""The telemetry a run asks for on its command line, as one :class:`Sink`.

``--rerun MODE`` (live traces, :mod:`rigctl.telemetry.rerun_sink`), ``--record FILE.mcap``
(every frame and tick, :mod:`rigctl.recording`) and ``--rerun-recording-id ID``,
the Rerun recording that the controller and the virtual rig share. The id defaults to
``$RIGCTL_RERUN_RECORDING_ID`` (so a launcher can hand one id to both processes it
starts), else a new one; ``args.rerun_recording_id`` holds the id in use.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import TYPE_CHECKING

import can

from rigctl.telemetry.record import NullSink, Sink, StateChange, TickRecord
from rigctl.telemetry.rerun_options import add_rerun_arguments

if TYPE_CHECKING:
    from drivers.profile import Profile
    from rigctl.params import Scenario


class FanOut:
    """Several sinks as one; each takes the records without blocking."""

    def __init__(self, sinks: Sequence[Sink]) -> None:
        self.sinks = tuple(sinks)

    def frame(self, direction: str, msg: can.Message, tick: int) -> None:
        for s in self.sinks:
            s.frame(direction, msg, tick)

    def tick(self, record: TickRecord) -> None:
        for s in self.sinks:
            s.tick(record)

    def state(self, change: StateChange) -> None:
        for s in self.sinks:
            s.state(change)

    def close(self) -> None:
        """Close every sink, then raise the first failure (each sink's file is finished)."""
        failure: Exception | None = None
        for s in self.sinks:
            try:
                s.close()
            except Exception as exc:
                failure = failure or exc
        if failure is not None:
            raise failure


def add_telemetry_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rerun``, ``--rerun-recording-id`` and ``--record`` for ``rigctl run`` / ``sim``."""
    add_rerun_arguments(parser)
    parser.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record every CAN frame, the decoded signals and the controller's internals",
    )


def open_sink(
    args: argparse.Namespace,
    scenario: Scenario,
    profile: Profile | None = None,
    run_info: dict[str, str] | None = None,
) -> Sink:
    """The sinks ``args`` ask for (NullSink if none); close it after the run; a recording
    decodes the frames by ``profile``'s DBC and records its files, and ``run_info`` with
    the run's metadata. Raises ConfigError for
    a malformed ``--rerun``, RerunError/OSError if a sink cannot open."""
    sinks: list[Sink] = []
    rerun_mode = None
    if getattr(args, "rerun", None):
        from rigctl.telemetry.rerun_link import parse_rerun_mode
        from rigctl.telemetry.rerun_sink import RerunSink

        rerun_mode = parse_rerun_mode(args.rerun)  # before anything opens
    if getattr(args, "record", None):
        from rigctl.recording.writer import McapSink

        # rigctl sim runs in virtual time: no deadlines, as in lockstep
        simulated = getattr(args, "command", None) == "sim"
        lockstep = simulated or bool(getattr(args, "lockstep", False))
        run_info = ({"mode": "simulation"} if simulated else {}) | (run_info or {})
        if getattr(args, "bus", None):
            run_info["bus"] = str(args.bus)
        sinks.append(McapSink(args.record, scenario, lockstep=lockstep, run_info=run_info,
                              profile=profile))  # fmt: skip
    if rerun_mode is not None:
        try:
            sinks.append(RerunSink(rerun_mode, args.rerun_recording_id, scenario))
        except Exception:
            FanOut(sinks).close()  # a started MCAP recording is still finished
            raise
    if not sinks:
        return NullSink()
    return sinks[0] if len(sinks) == 1 else FanOut(sinks)
