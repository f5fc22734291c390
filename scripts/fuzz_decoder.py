#!/usr/bin/env python3
"""Fuzz the frame checks with N generated frames (default 100 000): no exception but
FrameError escapes, every invalid frame is rejected, every valid frame round-trips.

    .venv/bin/python scripts/fuzz_decoder.py [N]
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hypothesis import HealthCheck, given, settings

from tests.frame_fuzz import Tally, cases, check


def main() -> int:
    frames = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    tally = Tally()
    # each case makes two frames: a valid or mutated one, and a garbage one
    examples = (frames + 1) // 2

    @settings(max_examples=examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(cases())
    def run(case):
        check(case, tally)

    start = time.perf_counter()
    run()
    seconds = time.perf_counter() - start
    total = tally.valid + tally.invalid + tally.garbage
    print(f"{total} frames in {seconds:.1f} s: {tally.valid} valid ({tally.valid_round_trips} "
          f"round-tripped), {tally.invalid} invalid ({tally.invalid_rejected} rejected), "
          f"{tally.garbage} garbage; {len(tally.escaped)} exceptions escaped")  # fmt: skip
    for line in tally.escaped[:5] + tally.accepted_invalid[:5]:
        print("  ", line)
    ok = (not tally.escaped and tally.invalid_rejected == tally.invalid
          and tally.valid_round_trips == tally.valid and total >= frames)  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
