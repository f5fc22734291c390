"""A loop on a bus after its checks, as ``rigctl run`` and ``rigctl jog`` run it: the bus
opened, the real-time setup, the telemetry, the loop, its statistics and outputs."""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus import BUS_HELP
from rigctl import preflight
from rigctl.cli_common import write_output
from rigctl.errors import EXIT_OUTPUT, RigctlError
from rigctl.runtime.loop import DEFAULT_SPIN_S, MAX_SPIN_SHARE
from rigctl.runtime.realtime import LOCKSTEP_SPIN_S, MAX_LOCKSTEP_SPIN_S
from rigctl.telemetry.sinks import add_telemetry_arguments

if TYPE_CHECKING:
    from drivers.bus import BusSpec
    from drivers.profile import RoleCodec
    from rigctl.control.registry import Controller
    from rigctl.params import Scenario

MAX_RIG_TIMEOUT_S = 3600.0  # longer, and a lost rig is not noticed for an hour


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a loop on a bus, ``rigctl run``'s and ``rigctl jog``'s."""
    p.add_argument("--bus", default="auto", help=BUS_HELP)
    p.add_argument("--lockstep", action="store_true", help="tick on the rig's samples")
    p.add_argument("--rig-timeout", type=preflight.seconds(0.0, MAX_RIG_TIMEOUT_S),
                   default=10.0, help="s to wait for the rig")  # fmt: skip
    p.add_argument("--cpu", type=preflight.cpu_index, help="pin the loop to this CPU")
    p.add_argument("--spin-us", type=preflight.microseconds(MAX_LOCKSTEP_SPIN_S * 1e6),
                   help="µs spent polling the bus instead of sleeping: in real time before "
                        f"each deadline (default {DEFAULT_SPIN_S * 1e6:g}; at most "
                        f"{MAX_SPIN_SHARE * 100:g}%% of T_s), in lockstep after each sync "
                        f"(default {LOCKSTEP_SPIN_S * 1e6:g})")  # fmt: skip
    p.add_argument("--profile", type=Path, metavar="TOML",
                   help="the rig's frame layout: which DBC message and signal carries each "
                        "signal, units, integrity checks (configs/profiles/*.toml; default: "
                        "the shipped hst_e2e.toml)")  # fmt: skip
    p.add_argument("--dbc", type=Path,
                   help="the shipped layout's messages in another DBC file (instead of "
                        "--profile)")  # fmt: skip
    p.add_argument("--trace", type=Path, help="write the controller's trace here (.npz)")
    p.add_argument("--report", type=Path, help="write the run's statistics here (.json)")
    add_telemetry_arguments(p)


def run_on_bus(
    args: argparse.Namespace,
    spec: BusSpec,
    codec: RoleCodec,
    scenario: Scenario,
    *,
    controller: Controller | None = None,
    guard: Callable[[], None] | None = None,
    dp_abort_pa: float = math.inf,
    run_info: dict[str, str] | None = None,
) -> int:
    """The loop on the bus ``spec`` after the checks: ``rigctl run``'s, and ``rigctl jog``'s
    with its ``controller`` (a sequence player), its ``guard`` (the deadman, asked with
    every stop request; it raises SafetyFault to stop) and its abort limit. The outputs of
    ``args`` (--record, --rerun, --trace, --report) as ``rigctl run`` writes them."""
    import os

    from drivers.bus import BusConfigError, open_bus
    from rigctl.runtime.loop import ControlLoop, loop_spin_s, realtime_setup
    from rigctl.runtime.rig_io import RigInterface
    from rigctl.runtime.signals import RearmRequest, StopRequest
    from rigctl.telemetry.sinks import open_sink

    wait_rearm = getattr(args, "wait_rearm", False)
    try:
        bus = open_bus(spec)
    except BusConfigError as exc:
        print(f"rigctl: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest()
    mode = "lockstep" if args.lockstep else "real time"
    print(
        f"rigctl: {scenario.name} on {spec}, {mode}, {scenario.ticks} ticks of {scenario.t_s_s} s"
    )
    if not args.lockstep:
        print(f"rigctl: {realtime_setup(args.cpu)}")
    try:  # after the real-time setup: the telemetry workers inherit it
        sink = open_sink(args, scenario, codec.profile, run_info)
    except (RigctlError, OSError) as exc:
        bus.shutdown()
        print(f"rigctl: telemetry: {exc}", file=sys.stderr)
        return 2
    if args.rerun:
        print(f"rigctl: Rerun recording {args.rerun_recording_id} ({args.rerun})")
        if args.rerun.startswith("serve"):
            from rigctl.telemetry.rerun_link import parse_rerun_mode

            print(f"rigctl: connect a viewer: .venv/bin/rerun {parse_rerun_mode(args.rerun).url}")
    spin_s = loop_spin_s(scenario.t_s_s, args.lockstep,
                         None if args.spin_us is None else args.spin_us * 1e-6)  # fmt: skip
    loop = ControlLoop(RigInterface(bus, codec), scenario, sink=sink, lockstep=args.lockstep,
                       wait_rearm=wait_rearm, keep_trace=args.trace is not None,
                       rig_timeout_s=args.rig_timeout, spin_s=spin_s, controller=controller,
                       dp_abort_pa=dp_abort_pa)  # fmt: skip

    def stop_requested() -> bool:
        if guard is not None:
            guard()
        return stop()

    if wait_rearm:
        print(f"rigctl: after a safe stop, re-arm with: kill -USR1 {os.getpid()}")
    started = time.monotonic()
    written = True  # every output (checked before the run; the disk may still fill up)
    try:
        outcome = loop.run(stop=stop_requested, rearm=RearmRequest())
    finally:
        loop_wall_s = time.monotonic() - started
        bus.shutdown()
        close_sink(sink)
        if args.trace:
            written = write_output("rigctl", "--trace", args.trace,
                                   lambda: loop.save_trace(str(args.trace)))  # fmt: skip
    # the peak resident memory (getrusage reports KiB on Linux)
    stats = loop.stats.summary() | {
        "rss_max_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "loop_wall_s": loop_wall_s,  # from the warm-up to the safe values at the end
        # Riccati warm starts refused (residual above 1e-9), solved cold instead
        "cold_solves": loop.controller.cold_solves,
    }
    print(f"rigctl: {outcome.message} after {outcome.ticks} ticks; " + ", ".join(
        f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()
    ) + f", bad frames {loop.rig.frame_errors}" + (
        f" (last: {loop.rig.last_error})" if loop.rig.last_error else ""))  # fmt: skip
    if args.report:
        report = {"scenario": scenario.name, "bus": str(spec), "mode": mode,
                  "exit_code": outcome.exit_code, "message": outcome.message,
                  "frame_errors": loop.rig.frame_errors, "scheduler": stats}  # fmt: skip
        text = json.dumps(report, indent=2, sort_keys=True) + "\n"
        written &= write_output("rigctl", "--report", args.report,
                                lambda: args.report.write_text(text))  # fmt: skip
    if outcome.exit_code:
        print(f"rigctl: error: {outcome.message}", file=sys.stderr)
        return outcome.exit_code
    # stopped by a signal: the shell's convention, 128 + its number (130 for Ctrl-C)
    if stop.signal is not None:
        return 128 + stop.signal
    return 0 if written else EXIT_OUTPUT


def close_sink(sink) -> None:
    """Finish the recordings; a sink that failed during the run says so in one line."""
    from rigctl.telemetry.queue import TelemetryError

    try:
        sink.close()
    except TelemetryError as exc:
        print(f"rigctl: telemetry: {exc}", file=sys.stderr)
