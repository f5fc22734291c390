#!/usr/bin/env python3
"""What a tick costs once per period against back to back, measured in one run of this script.

    .venv/bin/python scripts/tick_warmth.py [--period-s 0.05] [--ticks 200] [--lead-s 0.0015]
                                            [--rounds 2]

``control_tick`` of the paper scenario replays the samples of its simulated run
(rigctl.analysis.compute_bench.replay_ticks_us), scheduled as the runtime's loop is (CPU 0,
SCHED_FIFO where permitted), in four ways, alternated ``--rounds`` times:

- back_to_back: one tick after the other (as ``rigctl bench``'s ``control_tick`` row);
- per_period: each tick at its deadline, ``--period-s`` apart, sleeping in between (as the
  real-time loop runs it, and ``rigctl bench``'s once-per-period row);
- per_period_warmed: the same, but ``--lead-s`` before each deadline a second controller
  ticks the previous tick's samples, then the replay spins to the deadline;
- per_period_spinning: each tick at its deadline, spinning through the period instead of
  sleeping (the CPU never halts, the tick's code is not run in between).

Prints each way's p50 and p99 in µs (the first 20 ticks left out: the cold solves) and the
ratio of its p50 to back_to_back's in the same round.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rigctl.analysis.compute_bench import replay_ticks_us  # noqa: E402
from rigctl.params import load_scenario  # noqa: E402
from rigctl.runtime.loop import realtime_setup  # noqa: E402

SETTLE_TICKS = 20  # the first ticks pay the cold Riccati solves and first-call costs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--period-s", type=float, default=0.05)
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--lead-s", type=float, default=0.0015)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    if not 0.0 < args.lead_s < args.period_s or args.ticks <= SETTLE_TICKS:
        parser.error(f"needs 0 < --lead-s < --period-s and --ticks > {SETTLE_TICKS}")
    print(realtime_setup(0))
    sc = load_scenario(ROOT / "configs/scenarios/paper.toml")
    print(f"control_tick of {sc.name}, {args.ticks} ticks, period {args.period_s * 1e3:g} ms, "
          f"lead {args.lead_s * 1e3:g} ms; load {os.getloadavg()[0]:.2f}")  # fmt: skip
    ways = {"back_to_back": (0.0, 0.0, True), "per_period": (args.period_s, 0.0, True),
            "per_period_warmed": (args.period_s, args.lead_s, True),
            "per_period_spinning": (args.period_s, args.period_s, False)}  # fmt: skip
    width = max(map(len, ways))
    for r in range(args.rounds):
        base = None
        for way, (period_s, lead_s, warm) in ways.items():
            us = replay_ticks_us(sc, args.ticks, period_s, lead_s, warm)[SETTLE_TICKS:]
            p50 = float(np.median(us))
            base = p50 if base is None else base
            p99 = np.percentile(us, 99)
            print(f"round {r + 1} {way:{width}s} p50 {p50:6.0f} µs  p99 {p99:6.0f} µs"
                  f"  {p50 / base:.2f}x back_to_back", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
