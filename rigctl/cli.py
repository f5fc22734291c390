"""Command line: ``rigctl sim``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rigctl.params import ConfigError


def _sim(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rigctl.params import load_scenario
    from rigctl.sim import report, simulate

    scenario = load_scenario(args.scenario)
    with tqdm(total=scenario.ticks, unit="tick", disable=None, leave=False) as bar:
        result = simulate(scenario, progress=lambda done: bar.update(done - bar.n))
    rep = report(result)
    print(
        f"{rep['scenario']}: {rep['ticks']} ticks, torque RMS error "
        f"{rep['torque_rms_error_nm']:.3f} N·m ({rep['torque_rms_error_percent_of_range']:.2f} % "
        f"of {rep['torque_range_nm']:.1f} N·m), max {rep['torque_max_error_nm']:.3f} N·m, "
        f"α_M RMS error {rep['alpha_m_rms_error']:.4f}, "
        f"ρ_max {rep['max_closed_loop_spectral_radius']:.3f}, "
        f"{rep['realtime_factor']:.0f}× real time"
    )
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
    if args.plot:
        from rigctl.plots import write_figures

        for path in write_figures(result, args.plot):
            print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rigctl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("sim", help="closed loop against the virtual plant, in virtual time")
    sim.add_argument("scenario", type=Path, help="a scenario TOML (configs/scenarios/*.toml)")
    sim.add_argument("--report", type=Path, help="write the JSON report here")
    sim.add_argument("--plot", type=Path, metavar="DIR", help="write PNGs like Figs. 7-13 here")
    sim.set_defaults(func=_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rigctl: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
