"""Run tests again and again, with the other core kept busy, and count the passes.

    scripts/flake-check TEST... [--runs 20] [--no-load] [--vcan]

Each TEST is a pytest node id or file. Every run is a fresh pytest process (so a test that
starts processes starts them anew). While the runs go, one busy process spins on the
machine's last CPU (``--no-load`` leaves the machine as it is). With ``--vcan`` the runs
go through scripts/vcan-run (one guest boot for all of them). Prints one line per test,
``N/RUNS ok``, and exits 1 unless every run of every test passed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from rigctl.bench import busy_core

ROOT = Path(__file__).resolve().parent.parent
PYTHON = ROOT / ".venv" / "bin" / "python"
# a generous bound on one run in the guest (a whole vcan suite pass takes 8-12 min)
VCAN_RUN_S = 1800


def pytest_argv(test: str) -> list[str]:
    return ["-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", test]


def run_host(test: str, runs: int) -> list[bool]:
    """Each failing run's whole output is kept in .flake-out/, one file per test and run."""
    out_dir = ROOT / ".flake-out"
    results = []
    for i in range(runs):
        t0 = time.monotonic()
        out = subprocess.run([str(PYTHON), *pytest_argv(test)], cwd=ROOT, capture_output=True,
                             text=True)  # fmt: skip
        results.append(out.returncode == 0)
        verdict = "ok" if out.returncode == 0 else f"FAILED (exit {out.returncode})"
        print(f"  {test} run {i + 1}/{runs}: {verdict} in {time.monotonic() - t0:.1f} s",
              flush=True)  # fmt: skip
        if out.returncode != 0:
            out_dir.mkdir(exist_ok=True)
            kept = out_dir / f"{test.replace('/', '_').replace(':', '_')}-run{i + 1}.out"
            kept.write_text(out.stdout + out.stderr)
            print("\n".join(out.stdout.splitlines()[-25:]), f"(whole output: {kept})",
                  sep="\n", flush=True)  # fmt: skip
    return results


def run_vcan(tests: list[str], runs: int) -> dict[str, list[bool]]:
    """All runs in one guest: a shell loop writes one line per run and test.

    Each run's output is kept in .vcan-out/flake-check/, one file per test and run, so that
    a failure can be read.
    """
    out = ROOT / ".vcan-out" / "flake-check"
    out.mkdir(parents=True, exist_ok=True)
    log = out / "results.log"
    log.unlink(missing_ok=True)
    # runs outer, tests inner: a guest stopped early leaves the same count for each test
    body = "; ".join(
        f"{PYTHON} {' '.join(pytest_argv(t))} -p no:hypothesispytest -p no:benchmark "
        f'> {out}/{k}-run$i.out 2>&1; echo "{t} $?" >> {log}'
        for k, t in enumerate(tests)
    )
    loop = f"for i in $(seq {runs}); do {body}; done"
    # vcan-run's default limit (20 min) is one suite pass; allow VCAN_RUN_S per run
    limit_s = VCAN_RUN_S * runs * len(tests)
    subprocess.run([str(ROOT / "scripts" / "vcan-run"), "--timeout", str(limit_s), "--", "sh",
                    "-c", loop], cwd=ROOT)  # fmt: skip
    results: dict[str, list[bool]] = {t: [] for t in tests}
    for line in log.read_text().splitlines() if log.exists() else []:
        test, _, code = line.rpartition(" ")
        results[test].append(code == "0")
    return results


def main(argv: list[str] | None = None) -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="flake-check", description=__doc__, formatter_class=raw)
    parser.add_argument("tests", nargs="+", help="pytest node ids or files")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--no-load", action="store_true", help="do not load the other core")
    parser.add_argument("--vcan", action="store_true", help="run in the vcan guest")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    with busy_core(not args.no_load):
        if args.vcan:
            results = run_vcan(args.tests, args.runs)
        else:
            results = {t: run_host(t, args.runs) for t in args.tests}
    load = "no load" if args.no_load else "the other core busy"
    for test, passed in results.items():
        print(f"{test}: {sum(passed)}/{args.runs} ok ({load})")
    return 0 if all(len(p) == args.runs and all(p) for p in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
