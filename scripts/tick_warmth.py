#!/usr/bin/env python3
"""What a tick costs once per period against back to back, measured in one run of this script.

    .venv/bin/python scripts/tick_warmth.py [--period-s 0.05] [--ticks 200] [--lead-s 0.0015]
                                            [--rounds 2]

``control_tick`` of the paper scenario runs on the samples of its simulated run, on CPU 0 at
SCHED_FIFO where permitted, the heap frozen (as the runtime's loop after its warm-up), in
three ways, alternated ``--rounds`` times:

- back_to_back: one tick after the other (as ``rigctl bench``'s compute step times it);
- per_period: each tick at its deadline, ``--period-s`` apart, sleeping in between (as the
  real-time loop runs it);
- per_period_warmed: the same, but ``--lead-s`` before each deadline a second controller
  ticks on the previous tick's samples (the same code on the same data, one tick behind),
  then the loop spins to the deadline: the caches and branch predictors hold the tick's
  code when it starts.

Prints each way's p50 and p99 in µs (the first 20 ticks left out) and the ratio of its p50
to back_to_back's in the same round.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rigctl.control.tick import control_tick, scenario_controller  # noqa: E402
from rigctl.names import Measurements  # noqa: E402
from rigctl.params import Scenario, load_scenario  # noqa: E402
from rigctl.sim import simulate  # noqa: E402

SETTLE_TICKS = 20  # the first ticks pay first-call costs


def samples_of(sc: Scenario, ticks: int) -> list[Measurements]:
    run = simulate(sc)
    columns = ("dp_meas_pa", "omega_m_meas_rad_per_s", "omega_p_meas_rad_per_s")
    rows = zip(*(run.column(c).tolist() for c in columns), strict=True)
    return [Measurements(*m) for m in rows][:ticks]


def timed(sc: Scenario, samples: list[Measurements], way: str, period_s: float,
          lead_s: float) -> np.ndarray:  # fmt: skip
    """µs of each tick, run ``way``."""
    ctrl, shadow = scenario_controller(sc), scenario_controller(sc)
    clock = time.perf_counter
    wall = []
    t0 = clock() + period_s
    for k, measured in enumerate(samples):
        deadline = t0 + k * period_s
        if way == "per_period":
            time.sleep(max(0.0, deadline - clock()))
        elif way == "per_period_warmed":
            time.sleep(max(0.0, deadline - lead_s - clock()))
            if k > 0:
                control_tick(shadow, sc, k - 1, samples[k - 1])
            while clock() < deadline:
                pass
        start = time.perf_counter_ns()
        control_tick(ctrl, sc, k, measured)
        wall.append(time.perf_counter_ns() - start)
    return np.array(wall[SETTLE_TICKS:], dtype=float) / 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--period-s", type=float, default=0.05)
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--lead-s", type=float, default=0.0015)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    if not 0.0 < args.lead_s < args.period_s or args.ticks <= SETTLE_TICKS:
        parser.error(f"needs 0 < --lead-s < --period-s and --ticks > {SETTLE_TICKS}")
    os.sched_setaffinity(0, {0})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except OSError as exc:
        print(f"SCHED_FIFO not permitted ({exc.strerror}): timed at the default policy")
    sc = load_scenario(ROOT / "configs/scenarios/paper.toml")
    samples = samples_of(sc, args.ticks)
    gc.collect()
    gc.freeze()
    print(f"control_tick of {sc.name}, {args.ticks} ticks, period {args.period_s * 1e3:g} ms, "
          f"lead {args.lead_s * 1e3:g} ms; load {os.getloadavg()[0]:.2f}")  # fmt: skip
    for r in range(args.rounds):
        base = None
        for way in ("back_to_back", "per_period", "per_period_warmed"):
            us = timed(sc, samples, way, args.period_s, args.lead_s)
            p50 = float(np.median(us))
            base = p50 if base is None else base
            print(f"round {r + 1} {way:18s} p50 {p50:6.0f} µs  p99 {np.percentile(us, 99):6.0f} µs"
                  f"  {p50 / base:.2f}x back_to_back", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
