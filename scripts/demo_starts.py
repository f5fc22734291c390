"""Start the main job again and again and count the clean exits.

    scripts/demo-starts [--runs 50] [--duration 3] [-- EXTRA rigctl demo ARGS]

Each run is ``rigctl demo`` on the embedded default bus with a scenario of ``--duration``
seconds (the paper scenario, cut short), as a new user would start it. Prints each run's
exit code and the first error line of a failed one, then ``N/RUNS ok``; exits 1 unless
every run exited 0.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def short_scenario(folder: Path, duration_s: float) -> Path:
    path = folder / "demo_start.toml"
    path.write_text(
        "[scenario]\n"
        f'base = "{CONFIGS / "scenarios" / "paper.toml"}"\n'
        f'rig = "{CONFIGS / "rig.toml"}"\n'
        f'controller = "{CONFIGS / "controller.toml"}"\n'
        'name = "demo_start"\n'
        f"duration_s = {duration_s}\n"
    )
    return path


def main(argv: list[str] | None = None) -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="demo-starts", description=__doc__, formatter_class=raw)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--duration", type=float, default=3.0, help="s of scenario per run")
    parser.add_argument("extra", nargs="*", help="more arguments for rigctl demo")
    args = parser.parse_args(argv)
    ok = 0
    with tempfile.TemporaryDirectory(prefix="demo-starts-") as tmp:
        scenario = short_scenario(Path(tmp), args.duration)
        for i in range(args.runs):
            t0 = time.monotonic()
            try:
                out = subprocess.run(
                    [str(ROOT / ".venv" / "bin" / "rigctl"), "demo", "--scenario", str(scenario),
                     "--rerun", f"save:{tmp}/demo.rrd", *args.extra],
                    cwd=tmp, capture_output=True, text=True, timeout=60 + 2 * args.duration,
                )  # fmt: skip
                code, text = out.returncode, out.stdout + out.stderr
            except subprocess.TimeoutExpired as exc:
                code, text = "timeout", str(exc)
            ok += code == 0
            why = "" if code == 0 else " " + next(
                (line for line in text.splitlines() if "error" in line.lower()), text[-200:]
            )  # fmt: skip
            print(f"run {i + 1}: exit {code} in {time.monotonic() - t0:.1f} s{why}", flush=True)
    print(f"{ok}/{args.runs} ok")
    return 0 if ok == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
