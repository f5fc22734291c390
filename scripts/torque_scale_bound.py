"""How well any law fed by Δp and ω_M could know the torque's scale on a campaign's plants.

Eq. (9) + (43) with k_M, k_P, leakage, C_H, d_V, Coulomb friction and J_V all scaled by one
factor μ give the same Δp and ω_M but for the sin and tan curvature, and μ times the torque
(tests/test_torque_scale.py). So the measurements fix the plant only up to μ: a law that
knew everything else would still have to guess μ, and the only knowledge of it is the
uncertainty box, which bounds every scaled parameter. For each of the campaign's draws
(rigctl.campaign.draws: the same plants as `rigctl campaign --samples N --seed S`) this
takes the μ the box leaves, [max 0.75/f, min 1.25/f] over the group's factors f for
±25 %, with the density μ^6 a uniform prior gives along it, and its median μ̂ as the best
guess. A law that takes the plant for the one μ̂ away holds μ̂ τ at the reference, so its
torque is off by 1/μ̂ - 1; the controllers, which take k_M for nominal, are off by
f_kM - 1. It prints both at the median, p95 and worst.

    .venv/bin/python scripts/torque_scale_bound.py [--samples 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rigctl.campaign import draws, load_uncertainty  # noqa: E402
from rigctl.identify.fit import COMMON_SCALE  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="torque_scale_bound", description=__doc__)
    parser.add_argument("--samples", type=int, default=200, help="draws (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="the campaign's seed (default 0)")
    args = parser.parse_args(argv)
    u = load_uncertainty()
    r = np.array([u[n] for n in COMMON_SCALE])
    f = np.array([[dict(d.factors)[n] for n in COMMON_SCALE]
                  for d in draws(u, args.samples, args.seed)])  # fmt: skip
    k_m = f[:, COMMON_SCALE.index("k_m_per_v")]
    lo = ((1.0 - r) / f).max(axis=1)  # the true plant is μ = 1; the box allows [lo, hi]
    hi = ((1.0 + r) / f).min(axis=1)
    n = len(COMMON_SCALE)  # the density μ^(n-1) along the orbit: its median
    best = ((lo**n + hi**n) / 2.0) ** (1.0 / n)
    for name, err in (("nominal k_M (the controllers)", np.abs(k_m - 1.0)),
                      ("best guess of μ from the box", np.abs(1.0 / best - 1.0))):  # fmt: skip
        print(f"{name:<32} relative torque error: median {np.median(err):.1%}, "
              f"p95 {np.percentile(err, 95):.1%}, worst {err.max():.1%}")  # fmt: skip
    print(
        f"the box leaves μ a range of median width {np.median(hi - lo):.3f} "
        f"({args.samples} draws, seed {args.seed})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
