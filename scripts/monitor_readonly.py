"""scripts/monitor_readonly.py [--seconds 60] [--profile P]: `rigctl monitor` beside a running
virtual rig and controller, proven to send nothing.

In a private network namespace (loopback alone; needs root), on UDP multicast: the
virtual rig and `rigctl run` of the paper scenario, and `rigctl monitor --duration S` under
strace, which logs every send system call the monitor's process makes (sendto, sendmsg,
sendmmsg: a CAN frame on python-can's UDP multicast bus is one of them; a write to its
stdout is not; nor is a query of the kernel's routing socket, AF_NETLINK to the kernel,
which python-can makes to find the loopback interface: those are counted apart). Prints the
monitor's last table, then one line: how many of the profile's mapped messages and signals it
showed with a rate, and the send calls (0 is the claim). Exits 1 unless every message was
shown, no send call was made and the controller was still running when the monitor ended.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from contextlib import ExitStack
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.bus import in_private_netns, private_netns_argv  # noqa: E402
from drivers.profile import DEFAULT_PROFILE, load_profile  # noqa: E402

PYTHON = ROOT / ".venv" / "bin" / "python"
SCENARIO = ROOT / "configs" / "scenarios" / "paper.toml"  # 80 s: it outlasts the monitor
SENDS = re.compile(r"\b(sendto|sendmsg|sendmmsg)\(")
KERNEL_QUERY = re.compile(r"sa_family=AF_NETLINK, nl_pid=0\b")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    args = parser.parse_args()
    if not in_private_netns():
        argv = [sys.executable, __file__, "--seconds", str(args.seconds), "--profile",
                str(args.profile.resolve())]  # fmt: skip
        return subprocess.run(private_netns_argv(argv), cwd=ROOT).returncode
    bus = ["--bus", "udp_multicast", "--profile", str(args.profile)]
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        logs = {name: Path(tmp, f"{name}.log") for name in ("rig", "controller")}
        started = {}
        for name, argv in (("rig", ["virtual_rig.cli"]), ("controller", ["rigctl.cli", "run"])):
            out = stack.enter_context(logs[name].open("w"))
            started[name] = subprocess.Popen(
                [PYTHON, "-m", *argv, *bus, "--scenario", SCENARIO], cwd=ROOT, stdout=out,
                stderr=subprocess.STDOUT)  # fmt: skip
        trace = Path(tmp, "monitor.strace")
        try:
            monitor = subprocess.run(
                ["strace", "-f", "-qq", "-e", "trace=sendto,sendmsg,sendmmsg", "-o", str(trace),
                 PYTHON, "-m", "rigctl.cli", "monitor", *bus, "--duration", str(args.seconds),
                 "--every", "5"],
                cwd=ROOT, capture_output=True, text=True, timeout=args.seconds + 120,
            )  # fmt: skip
        finally:
            controller_ran = started["controller"].poll() is None
            for proc in reversed(started.values()):
                proc.terminate()
                proc.wait(30)
        if not controller_ran:
            for name, log in logs.items():
                print(f"--- {name}'s output:", log.read_text(), sep="\n")
        calls = [line for line in trace.read_text().splitlines() if SENDS.search(line)]
    sends = [line for line in calls if not KERNEL_QUERY.search(line)]
    table = monitor.stdout.strip().split("\n\n")[-1]
    print(table)
    profile = load_profile(args.profile)
    # in real time every mapped message is on the bus but lockstep's sync
    mapped: dict[str, set[str]] = {}
    for sig in profile.signals.values():
        mapped.setdefault(sig.message, set()).add(sig.signal)
    mapped.pop(profile.signals["sync_tick"].message, None)
    rows = {line.split()[0]: line for line in table.splitlines() if line.strip()}
    ids = {m.name: m.frame_id for m in profile.db.messages}
    shown = [name for name, signals in mapped.items() if name in rows
             and re.match(rf"{name}\s+0x{ids[name]:03X}\s+[1-9]", rows[name])
             and all(f" {sig} " in rows[name] + " " for sig in signals)]  # fmt: skip
    n_signals = sum(len(mapped[name]) for name in shown)
    print(f"monitor {args.seconds:g} s on {profile.name} (exit {monitor.returncode}): "
          f"{len(shown)} of {len(mapped)} mapped messages shown with a rate and all their "
          f"signals ({n_signals}); send calls of its process: {len(sends)} (and "
          f"{len(calls) - len(sends)} queries of the kernel's netlink socket); controller "
          f"{'running' if controller_ran else 'stopped'} at the end")  # fmt: skip
    for line in sends[:5]:
        print(f"  {line}")
    ok = monitor.returncode == 0 and len(shown) == len(mapped) and not sends and controller_ran
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
