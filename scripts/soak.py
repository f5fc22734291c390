#!/usr/bin/env python3
"""Soak: the virtual rig and the controller as two processes for a long run, watching the
controller's resident memory (and, in real time, its deadline misses).

    .venv/bin/python scripts/soak.py                  # 72 000 lockstep ticks (1 h of rig time)
    .venv/bin/python scripts/soak.py --realtime 600   # 10 min at 20 Hz

On a host without vcan0 it runs over UDP multicast in a private network namespace (root).
"""

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.bus import in_private_netns, network_interfaces, private_netns_argv  # noqa: E402


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ticks", type=int, default=72_000, help="lockstep ticks")
    parser.add_argument(
        "--realtime", type=float, metavar="S", help="real time for S seconds instead"
    )
    args = parser.parse_args()
    bus = "socketcan:vcan0" if "vcan0" in network_interfaces() else "udp_multicast"
    if bus == "udp_multicast" and not in_private_netns():
        return subprocess.call(private_netns_argv([sys.executable, *sys.argv]))

    t_s = 0.05
    duration = args.realtime if args.realtime else args.ticks * t_s
    with tempfile.TemporaryDirectory() as tmp:
        scenario = Path(tmp) / "soak.toml"
        cfg = ROOT / "configs"
        scenario.write_text(
            f'[scenario]\nbase = "{cfg}/scenarios/paper.toml"\nname = "soak"\n'
            f"duration_s = {duration}\n"
            f'rig = "{cfg}/rig.toml"\ncontroller = "{cfg}/controller.toml"\n'
        )
        mode = [] if args.realtime else ["--lockstep"]
        rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", "--bus", bus,
                                "--scenario", str(scenario), *mode], cwd=ROOT,
                               stderr=subprocess.DEVNULL)  # fmt: skip
        report = Path(tmp) / "run.json"
        ctl = subprocess.Popen([sys.executable, "-m", "rigctl.cli", "run", "--bus", bus,
                                "--scenario", str(scenario), "--report", str(report),
                                "--rig-timeout", "60", *mode], cwd=ROOT)  # fmt: skip
        samples: list[tuple[float, int]] = []

        def sample() -> None:
            while ctl.poll() is None:
                try:
                    samples.append((time.monotonic(), rss_kib(ctl.pid)))
                except (OSError, RuntimeError):
                    return
                time.sleep(1.0)

        watcher = threading.Thread(target=sample, daemon=True)
        start = time.monotonic()
        watcher.start()
        code = ctl.wait()
        rig.terminate()
        rig.wait(30)
        watcher.join(5)
        elapsed = time.monotonic() - start
        stats = json.loads(report.read_text())["scheduler"] if report.exists() else {}
    # the first 10 % of the run is warm-up (imports, first allocations, caches)
    settled = [kib for t, kib in samples if t - start >= 0.1 * elapsed]
    growth_mib = (settled[-1] - settled[0]) / 1024 if len(settled) >= 2 else float("nan")
    summary = {
        "bus": bus, "mode": "real time" if args.realtime else "lockstep", "exit_code": code,
        "wall_s": round(elapsed, 1), "ticks": stats.get("ticks"),
        "rss_start_mib": round(settled[0] / 1024, 1) if settled else None,
        "rss_end_mib": round(settled[-1] / 1024, 1) if settled else None,
        "rss_growth_mib": round(growth_mib, 2), "scheduler": stats,
    }  # fmt: skip
    print(json.dumps(summary, indent=2))
    return 0 if code == 0 and growth_mib <= 5.0 else 1


if __name__ == "__main__":
    sys.exit(main())
