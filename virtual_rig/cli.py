"""``virtual-rig``: the emulated HST rig as its own process on the bus."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

from drivers.bus import BusConfigError, open_bus, parse_bus_spec
from rigctl.params import ConfigError, load_scenario
from rigctl.runtime.signals import StopRequest
from rigctl.telemetry.queue import TelemetryError
from rigctl.telemetry.sinks import add_rerun_arguments, open_rig_truth
from virtual_rig.faults import parse_fault
from virtual_rig.nodes import VirtualRig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="virtual-rig", description=__doc__)
    parser.add_argument("--bus", default="auto", help="socketcan:vcan0 | udp_multicast | auto")
    parser.add_argument("--scenario", type=Path, required=True, help="scenario TOML")
    parser.add_argument("--lockstep", action="store_true", help="advance on LOCKSTEP_SYNC")
    parser.add_argument("--duration", type=float, help="real time: stop after this many s")
    parser.add_argument("--trace", type=Path, help="write the plant's truth here (.npz)")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="SPEC",
        help="NAME:TARGET@START+DURATION[=PARAM], e.g. drop:DP_SENSOR@5+1",
    )  # fmt: skip
    add_rerun_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="virtual-rig: %(message)s")
    log = logging.getLogger("virtual_rig")
    try:
        scenario = load_scenario(args.scenario)
        faults = tuple(parse_fault(text) for text in args.fault)
        spec = parse_bus_spec(args.bus)
        if (
            any(f.name == "bus_loss" for f in scenario.faults + faults)
            and spec.interface != "socketcan"
        ):
            raise BusConfigError(f"fault bus_loss needs a SocketCAN interface, not {spec}")
        bus = open_bus(spec)
    except (ConfigError, BusConfigError, ValueError) as exc:
        print(f"virtual-rig: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest()
    truth = None
    if args.rerun:  # Rerun is imported only when asked for (seconds in the vcan guest)
        from rigctl.telemetry.rerun_sink import RerunError

        try:
            truth = open_rig_truth(args)
        except (ValueError, RerunError) as exc:
            print(f"virtual-rig: --rerun: {exc}", file=sys.stderr)
            bus.shutdown()
            return 2
    rig = VirtualRig(bus, scenario, faults=faults, truth=truth,
                     set_link=lambda up: _ip_link(spec.channel, up))  # fmt: skip
    log.info("on %s, %s, scenario %s", spec, "lockstep" if args.lockstep else "real time",
             scenario.name)  # fmt: skip
    code = 0
    try:
        if args.lockstep:
            rig.run_lockstep(stop=stop)
        else:
            rig.run_realtime(args.duration, stop=stop)
    except TimeoutError as exc:
        log.error("%s", exc)
        code = 3
    finally:
        rig.faults.close()
        bus.shutdown()
        if truth is not None:
            try:
                truth.close()
            except TelemetryError as exc:  # in serve mode the controller's proxy may be gone
                log.warning("rerun: %s", exc)
        if args.trace:
            rig.log.save(str(args.trace), rig.events)
    injected = {name: n for name, n in rig.faults.injected.items() if n}
    if injected:
        log.info("faults injected (frames or steps): %s", injected)
    log.info("stopped after %d logged ticks, %d bad command frames; true torque RMS error "
             "%.3f N·m after 2 s", len(rig.log.ticks), rig.frame_errors,
             rig.log.torque_rms_error_nm(scenario))  # fmt: skip
    return code


def _ip_link(interface: str, up: bool) -> None:
    subprocess.run(["ip", "link", "set", interface, "up" if up else "down"], check=True)


if __name__ == "__main__":
    sys.exit(main())
