"""``virtual-rig``: the emulated HST rig as its own process on the bus."""

from __future__ import annotations

import argparse
import logging
import math
import os
import subprocess
import sys
from pathlib import Path

from drivers.bus import BUS_HELP, BusConfigError, open_bus
from rigctl import preflight
from rigctl.cli_common import add_version, plain_help, run_command, write_output
from rigctl.errors import EXIT_OUTPUT, RigctlError
from rigctl.params import MAX_DURATION_S, ConfigError, Fault, Scenario
from rigctl.runtime.realtime import LOCKSTEP_SPIN_S, MAX_LOCKSTEP_SPIN_S, hold_wakeup_latency
from rigctl.runtime.signals import StopRequest
from rigctl.telemetry.queue import TelemetryError
from rigctl.telemetry.rerun_options import add_rerun_arguments, open_rig_truth
from virtual_rig.faults import parse_fault
from virtual_rig.nodes import LOCKSTEP_SILENCE_TIMEOUT_S, LOCKSTEP_START_TIMEOUT_S, VirtualRig

IP_LINK_TIMEOUT_S = 5.0
RIG_PRIORITY = 45  # SCHED_FIFO, below the controller loop's 50


def main(argv: list[str] | None = None) -> int:
    return run_command("virtual-rig", lambda: _run(build_parser().parse_args(argv)))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="virtual-rig", description=__doc__)
    add_version(parser)
    parser.add_argument(
        "--bus",
        default="auto",
        help=BUS_HELP,
    )
    parser.add_argument("--scenario", type=Path, required=True, help="scenario TOML")
    parser.add_argument("--jog", type=Path, metavar="SEQUENCE",
                        help="the rig of `rigctl jog SEQUENCE`: the scenario's plant at the "
                             "sequence's tick, duration and pump speeds")  # fmt: skip
    parser.add_argument("--profile", type=Path, metavar="TOML",
                        help="the frame layout the rig speaks (configs/profiles/*.toml; "
                             "default: the shipped hst_e2e.toml)")  # fmt: skip
    parser.add_argument("--lockstep", action="store_true",
                        help="advance on LOCKSTEP_SYNC; end with the controller (its SAFE_STOP "
                             f"heartbeat), or {LOCKSTEP_SILENCE_TIMEOUT_S:g} s after its last "
                             f"frame ({LOCKSTEP_START_TIMEOUT_S:g} s for its first)")  # fmt: skip
    parser.add_argument("--spin-us", type=preflight.microseconds(MAX_LOCKSTEP_SPIN_S * 1e6),
                        default=LOCKSTEP_SPIN_S * 1e6,
                        help="lockstep: µs after each of the controller's frames spent "
                             "polling the bus instead of sleeping (default "
                             f"{LOCKSTEP_SPIN_S * 1e6:g})")  # fmt: skip
    parser.add_argument("--duration", type=preflight.seconds(0.0, MAX_DURATION_S),
                        help="real time: stop after this many s")  # fmt: skip
    parser.add_argument("--trace", type=Path, help="write the plant's truth here (.npz)")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="SPEC",
        help="NAME:TARGET@START+DURATION[=PARAM], e.g. drop:DP_SENSOR@5+1",
    )  # fmt: skip
    add_rerun_arguments(parser)
    plain_help(parser)
    return parser


def _run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="virtual-rig: %(message)s")
    log = logging.getLogger("virtual_rig")
    problems = preflight.outputs(args, rerun_files="rig")
    spec = preflight.bus(args.bus, problems)
    codec = preflight.role_codec(args.profile, None, problems, lockstep=args.lockstep)
    scenario = preflight.scenario(args.scenario, problems)
    if args.jog is not None and scenario is not None:
        scenario = _jogged(scenario, args.jog, problems)
    if scenario is not None and codec is not None:
        preflight.sensor_cycle(scenario.t_s_s, f"{args.scenario}:scenario.t_s_s", codec,
                                problems, lockstep=args.lockstep)  # fmt: skip
    faults = _faults(args.fault, scenario, args.duration, problems)
    losses = any(f.name == "bus_loss" for f in (scenario.faults if scenario else ()) + faults)
    if spec is not None and spec.interface != "socketcan" and losses:
        problems.append(f"fault bus_loss needs a SocketCAN interface, not {spec}")
    if spec is None or scenario is None or codec is None or problems:
        return preflight.refuse("virtual-rig", problems)
    try:
        bus = open_bus(spec)
    except BusConfigError as exc:
        return preflight.refuse("virtual-rig", [str(exc)])
    stop = StopRequest()
    truth = None
    if args.rerun:  # Rerun is imported only when asked for (seconds in the vcan guest)
        try:
            truth = open_rig_truth(args)
        except RigctlError as exc:
            print(f"virtual-rig: --rerun: {exc}", file=sys.stderr)
            bus.shutdown()
            return 2
    rig = VirtualRig(bus, scenario, codec, faults=faults, truth=truth,
                     set_link=lambda up: _ip_link(spec.channel, up))  # fmt: skip
    log.info("on %s, %s, scenario %s", spec, "lockstep" if args.lockstep else "real time",
             scenario.name)  # fmt: skip
    if not args.lockstep:
        log.info("%s", _hardware_priority())
    code = 0
    try:
        if args.lockstep:
            rig.run_lockstep(stop=stop, spin_s=args.spin_us * 1e-6)
        else:
            rig.run_realtime(args.duration, stop=stop)
    except (TimeoutError, LinkError) as exc:
        log.error("%s", exc)
        code = 3
    finally:
        try:
            rig.faults.close()
        except LinkError as exc:
            log.error("%s", exc)
            code = 3
        bus.shutdown()
        if truth is not None:
            try:
                truth.close()
            except TelemetryError as exc:  # in serve mode the controller's proxy may be gone
                log.warning("rerun: %s", exc)
        if args.trace and not write_output(
            "virtual-rig", "--trace", args.trace, lambda: rig.log.save(str(args.trace), rig.events)
        ):
            code = code or EXIT_OUTPUT  # the rig's own outcome first
    injected = {name: n for name, n in rig.faults.injected.items() if n}
    if injected:
        log.info("faults injected (frames or steps): %s", injected)
    log.info("stopped after %d logged ticks, %d bad command frames; true torque RMS error "
             "%.3f N·m after 2 s", len(rig.log.ticks), rig.frame_errors,
             rig.log.torque_rms_error_nm(scenario))  # fmt: skip
    return code


def _jogged(scenario: Scenario, sequence: Path, problems: list[str]) -> Scenario | None:
    from rigctl.identify.plan import jog_scenario, load_experiment
    from rigctl.params import ConfigError

    try:
        return jog_scenario(scenario, load_experiment(sequence))[0]
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None


def _faults(specs: list[str], scenario: Scenario | None, duration_s: float | None,
            problems: list[str]) -> tuple[Fault, ...]:  # fmt: skip
    """The --fault specs; one that starts after the run ends would never act."""
    faults = []
    for text in specs:
        try:
            fault = parse_fault(text)
        except ConfigError as exc:
            problems.extend(str(exc).splitlines())
            continue
        end_s = max(scenario.duration_s if scenario else math.inf, duration_s or 0.0)
        if fault.start_s >= end_s:
            problems.append(f"--fault '{text}': start_s: {fault.start_s:g} s is not before the "
                            f"run's end at {end_s:g} s: the fault would never act")  # fmt: skip
        faults.append(fault)
    return tuple(faults)


class LinkError(RigctlError, RuntimeError):
    """bus_loss could not take the interface down or bring it back up."""


def _hardware_priority() -> str:
    """SCHED_FIFO just below the controller's (50) and a wake-up latency of 0 µs, where
    permitted: the rig stands for hardware, whose sensor nodes keep their 10 ms cycle
    whatever else the machine runs."""
    latency = hold_wakeup_latency()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RIG_PRIORITY))
    except OSError as exc:
        return f"real-time: not permitted ({exc.strerror}); the cycle may slip under load"
    return f"real-time: SCHED_FIFO {RIG_PRIORITY}, " + (latency or "wake-up latency 0 µs")


def _ip_link(interface: str, up: bool) -> None:
    argv = ["ip", "link", "set", interface, "up" if up else "down"]
    try:  # bounded: the rig's loop waits on it
        subprocess.run(argv, check=True, capture_output=True, timeout=IP_LINK_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError) as exc:
        raise LinkError(f"fault bus_loss: {' '.join(argv)}: {exc}") from None


if __name__ == "__main__":
    sys.exit(main())
