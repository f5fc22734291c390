#!/usr/bin/env python3
"""The campaign's speed-up from 1 to 2 Dask workers, measured in one run of this script.

    .venv/bin/python scripts/campaign_scaling.py [--samples 20] [--scenario F] [--seed 0]

The same campaign (every controller on ``--samples`` draws of the scenario) runs on a
LocalCluster of 1 worker, of 2, of 2 again and of 1 again (ABBA: a load on the machine
that drifts linearly over the measurement weighs on both equally); each cluster is
started and warmed up first (every worker imports rigctl and builds the gain-scheduled
PI's table for the nominal model, which it then caches), and the time from submitting the
runs to the last result is summed per worker count. Every table must be byte for byte
equal. Prints the times, the ratio and the load average of the machine before and after
(a shared machine's other load slows both).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rigctl.campaign import dask_client, load_uncertainty, timed_campaign, write_table  # noqa: E402
from rigctl.control.registry import CONTROLLERS  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", type=Path, default=ROOT / "configs/scenarios/paper.toml")
    args = parser.parse_args()
    uncertainty = load_uncertainty()
    times, tables = {1: 0.0, 2: 0.0}, []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for i, workers in enumerate((1, 2, 2, 1)):
            with dask_client(workers) as client:
                rows, elapsed = timed_campaign(client, args.scenario, list(CONTROLLERS),
                                               args.samples, args.seed, uncertainty)  # fmt: skip
            times[workers] += elapsed
            path = Path(tmp, f"runs{i}.csv")
            write_table(rows, path)
            tables.append(path.read_bytes())
            print(f"{workers} worker(s): {len(rows)} runs in {elapsed:.1f} s")
    load_after = os.getloadavg()
    same = all(t == tables[0] for t in tables)
    print(f"speed-up 2 workers vs 1: {times[1] / times[2]:.2f}x; tables identical: {same}")
    print(f"load average (1, 5, 15 min) before {load_before}, after {load_after} "
          f"on {os.cpu_count()} CPUs")  # fmt: skip
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
