"""The full loop at every corner of the ±25 % mismatch box, not only the cases `rigctl
verify` certifies: each of the nine parameter groups at -25 % or +25 %, 2^9 plants, each
linearised at the trims of a coarse grid; prints the worst corners and how many exceed
the bound.

    .venv/bin/python scripts/mismatch_corners.py [--nodes 3] [--worst 10]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rigctl.analysis import full_loop  # noqa: E402
from rigctl.params import load_scenario  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mismatch_corners", description=__doc__)
    parser.add_argument("--nodes", type=int, default=3, help="grid nodes per axis (≥ 2)")
    parser.add_argument("--worst", type=int, default=10, help="corners to print")
    args = parser.parse_args(argv)
    sc = load_scenario(ROOT / "configs" / "scenarios" / "paper.toml")
    nodes = (args.nodes,) * 3
    start = time.perf_counter()
    rows, residual = [], 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=len(full_loop.PARAMETER_GROUPS)):
        m = full_loop.case_map(full_loop.corner(signs), sc.model, sc.controller, sc.t_s_s, nodes)
        i = int(np.argmax(m.rho_controlled))
        rows.append((float(m.rho_controlled[i]), m.case.name, m.points[i]))
        residual = max(residual, float(m.residual.max()))
    rows.sort(key=lambda r: -r[0])
    print(f"{len(rows)} corners x {np.prod(nodes)} trims in {time.perf_counter() - start:.0f} s")
    for rho, name, (alpha_m, omega_p, tau) in rows[: args.worst]:
        print(f"  ρ {rho:.4f} at α_M,d {alpha_m:.2f}, ω_P {omega_p:.0f} rad/s, τ_d {tau:.1f} "
              f"N·m: {name}")  # fmt: skip
    over = [r for r in rows if r[0] > full_loop.RHO_MAX]
    print(f"above {full_loop.RHO_MAX}: {len(over)}; above 1: {sum(r[0] > 1 for r in rows)}")
    print(f"largest trim residual {residual:.1e} (verify asks <= 1e-8)")
    return 1 if over or residual > 1e-8 else 0


if __name__ == "__main__":
    sys.exit(main())
