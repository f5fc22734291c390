#!/usr/bin/env python3
"""What telemetry costs the control loop: real-time runs with it off and on, in one process.

Each round runs the scenario in real time against the virtual rig (python-can's virtual
bus, the rig in a thread, as the runtime tests do): once with no telemetry, once with the
MCAP recording and the Rerun sink (``save`` to a file: no viewer needed), alternating so
that drift in the machine's load hits both alike. As ``rigctl run``, the process asks for
SCHED_FIFO and mlockall first (its threads inherit them). Every tick's compute time (read
-> write) and wake-up lateness are taken from the tick records, exactly; the goal is a
compute p99 at most 10 % above the baseline and no added deadline miss.

    .venv/bin/python scripts/bench_telemetry.py [--seconds 20] [--rounds 3] [--report FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import tempfile
import threading
import uuid
from pathlib import Path

import can
import numpy as np

from rigctl.params import CONFIG_DIR, Scenario, load_scenario
from rigctl.recording.writer import McapSink
from rigctl.runtime.loop import ControlLoop, realtime_setup
from rigctl.runtime.rig_io import RigInterface
from rigctl.telemetry.record import NullSink, Sink, TickRecord
from rigctl.telemetry.rerun_link import parse_rerun_mode
from rigctl.telemetry.rerun_sink import RerunSink
from rigctl.telemetry.sinks import FanOut
from virtual_rig.nodes import VirtualRig

_channels = itertools.count()


class Timing(NullSink):
    """Each tick's compute time and lateness (the same few appends with telemetry on or off)."""

    def __init__(self) -> None:
        self.compute_s: list[float] = []
        self.lateness_s: list[float] = []

    def tick(self, record: TickRecord | None) -> None:
        if record is not None:
            self.compute_s.append(record.compute_s)
            self.lateness_s.append(record.lateness_s)


def run(scenario: Scenario, telemetry: Sink | None) -> dict[str, float | int | str]:
    channel = f"bench-{next(_channels)}"
    rig_bus, ctl_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    rig = VirtualRig(rig_bus, scenario)
    stop = threading.Event()
    thread = threading.Thread(target=rig.run_realtime, kwargs={"stop": stop.is_set}, daemon=True)
    thread.start()
    timing = Timing()
    sink = timing if telemetry is None else FanOut([timing, telemetry])
    loop = ControlLoop(RigInterface(ctl_bus), scenario, sink=sink)
    outcome = loop.run()
    stop.set()
    thread.join(5)
    sink.close()
    rig_bus.shutdown()
    ctl_bus.shutdown()
    compute, lateness = 1e3 * np.array(timing.compute_s), 1e3 * np.array(timing.lateness_s)
    dropped = {} if telemetry is None else {
        type(s).__name__: dict(s.dropped) for s in telemetry.sinks  # type: ignore[attr-defined]
    }  # fmt: skip
    return {
        "telemetry": "off" if telemetry is None else "on",
        "outcome": outcome.message,
        "ticks": len(compute),
        "compute_p50_ms": float(np.percentile(compute, 50)),
        "compute_p99_ms": float(np.percentile(compute, 99)),
        "compute_max_ms": float(compute.max()),
        "compute_max_at_tick": int(compute.argmax()),
        "lateness_p99_ms": float(np.percentile(lateness, 99)),
        "deadline_misses": loop.stats.misses,
        "dropped": json.dumps(dropped),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", type=Path, default=CONFIG_DIR / "scenarios" / "paper.toml")
    parser.add_argument("--seconds", type=float, default=20.0, help="per run")
    parser.add_argument("--rounds", type=int, default=3, help="off/on pairs")
    parser.add_argument("--cpu", type=int, help="pin the process to this CPU")
    parser.add_argument("--report", type=Path, help="write the figures here (.json)")
    args = parser.parse_args(argv)
    scenario = dataclasses.replace(load_scenario(args.scenario), duration_s=args.seconds)
    print(realtime_setup(args.cpu), flush=True)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-telemetry-") as tmp:
        for i in range(args.rounds):
            runs.append(run(scenario, None))
            telemetry = FanOut([
                McapSink(Path(tmp, f"run{i}.mcap"), scenario),
                RerunSink(parse_rerun_mode(f"save:{tmp}/run{i}.rrd"), uuid.uuid4().hex, scenario),
            ])  # fmt: skip
            runs.append(run(scenario, telemetry))
            for r in runs[-2:]:
                print(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                               for k, v in r.items()), flush=True)  # fmt: skip
    off = [r for r in runs if r["telemetry"] == "off"]
    on = [r for r in runs if r["telemetry"] == "on"]
    p99_off = float(np.median([r["compute_p99_ms"] for r in off]))
    p99_on = float(np.median([r["compute_p99_ms"] for r in on]))
    misses = [sum(int(r["deadline_misses"]) for r in group) for group in (off, on)]
    summary = {
        "compute_p99_off_ms": p99_off,
        "compute_p99_on_ms": p99_on,
        "overhead_percent": 100.0 * (p99_on / p99_off - 1.0),
        "deadline_misses_off": misses[0],
        "deadline_misses_on": misses[1],
    }
    print(f"compute p99 (median of {args.rounds} runs each): off {p99_off:.3f} ms, on "
          f"{p99_on:.3f} ms ({summary['overhead_percent']:+.1f} %); deadline misses off "
          f"{misses[0]}, on {misses[1]}")  # fmt: skip
    if args.report:
        args.report.write_text(json.dumps({"runs": runs, "summary": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
