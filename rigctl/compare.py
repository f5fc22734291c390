"""``rigctl compare SCENARIO... [--controllers A,B,...]``: the controllers of
rigctl.control.registry side by side on the same scenarios, in virtual time.

Each (scenario, controller) is one ``rigctl sim`` run (same plant, same noise seed), and its
figures are those of sim's report (rigctl.sim.report): the torque error (true torque
minus the reference as given) over the whole run, after the first 2 s, and in the settled
window (outside 1 s after the start and each step), the oscillation in the last 2 s, and
the ticks at which u_P was clipped; added here are the time in saturation and the control
effort, the RMS of u_P and of its increments u_P(k) - u_P(k-1). The table goes to stdout,
``--report`` writes it as JSON keyed by controller then scenario, with the ratios of the
full structure's torque RMS errors to the gain-scheduled PI's and those of the step floor
(rigctl.sim.step_floor: a loop exact but at each reference step's first tick, where its
torque was set before the step was known) to the same, a ratio no controller fed r(k) at
tick k gets far below; and
``--plot DIR`` writes one overlay figure per scenario.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rigctl import preflight
from rigctl.control.registry import CONTROLLERS, DEFAULT_CONTROLLER, unknown_controller
from rigctl.errors import writing
from rigctl.sim import report, simulate

if TYPE_CHECKING:
    from rigctl.params import Scenario
    from rigctl.sim import SimResult

# the figures of sim's report that the comparison keeps
REPORT_KEYS = (
    "torque_rms_error_nm",
    "torque_max_error_nm",
    "torque_rms_error_whole_run_nm",
    "torque_max_error_whole_run_nm",
    "torque_rms_step_floor_nm",
    "torque_rms_step_floor_whole_run_nm",
    "torque_rms_error_settled_nm",
    "torque_max_error_settled_nm",
    "torque_error_highpass_rms_tail_nm",
    "ticks_u_p_saturated",
    "max_abs_u_p_v",
)
METRIC_KEYS = (*REPORT_KEYS, "u_p_saturated_s", "u_p_rms_v", "u_p_increment_rms_v")
BASELINE = "gs_pi"  # the state of practice the full structure is measured against
RATIO_KEYS = ("torque_rms_error_nm", "torque_rms_error_whole_run_nm",
              "torque_rms_error_settled_nm")  # fmt: skip
# per window, the RMS of the error no controller fed r(k) at tick k avoids (sim.step_floor)
FLOOR_KEYS = {"torque_rms_error_nm": "torque_rms_step_floor_nm",
              "torque_rms_error_whole_run_nm": "torque_rms_step_floor_whole_run_nm"}  # fmt: skip


def run_metrics(result: SimResult) -> dict[str, float]:
    """METRIC_KEYS of one run (module docstring)."""
    rep = report(result, spectral=False)
    u_p = result.column("u_p_v")
    out = {key: rep[key] for key in REPORT_KEYS}
    out["u_p_saturated_s"] = rep["ticks_u_p_saturated"] * result.scenario.t_s_s
    out["u_p_rms_v"] = float(np.sqrt(np.mean(u_p**2)))
    out["u_p_increment_rms_v"] = float(np.sqrt(np.mean(np.diff(u_p) ** 2))) if u_p.size > 1 else 0.0
    return out


def ratios(table: dict[str, dict[str, dict[str, float]]], scenario: str) -> dict[str, float]:
    """The full structure's RATIO_KEYS over the gain-scheduled PI's, if both ran."""
    if DEFAULT_CONTROLLER not in table or BASELINE not in table:
        return {}
    full, base = table[DEFAULT_CONTROLLER][scenario], table[BASELINE][scenario]
    return {key: _ratio(full[key], base[key]) for key in RATIO_KEYS}


def floor_ratios(table: dict[str, dict[str, dict[str, float]]], scenario: str) -> dict[str, float]:
    """The step floor over the gain-scheduled PI's error, per window of FLOOR_KEYS: the
    ratio to it of a loop exact but where no controller fed r(k) at tick k can be (the
    floor is the scenario's, the same in every controller's row)."""
    if BASELINE not in table:
        return {}
    base = table[BASELINE][scenario]
    return {key: _ratio(base[floor], base[key]) for key, floor in FLOOR_KEYS.items()}


def _ratio(x: float, of: float) -> float:
    return x / of if of > 0 else float("inf")


def format_table(table: dict[str, dict[str, dict[str, float]]], scenarios: list[str]) -> str:
    """One line per scenario and controller, the ratios below each scenario."""
    head = (
        f"{'scenario':<16} {'controller':<8} {'RMS 2s':>7} {'RMS':>7} {'max':>7} "
        f"{'RMS set':>7} {'max set':>7} {'sat s':>6} {'u_P RMS':>7} {'Δu_P RMS':>8}"
    )
    lines = [head, "-" * len(head)]
    for sc in scenarios:
        for name, per_scenario in table.items():
            m = per_scenario[sc]
            lines.append(
                f"{sc:<16} {name:<8} {m['torque_rms_error_nm']:7.3f} "
                f"{m['torque_rms_error_whole_run_nm']:7.3f} "
                f"{m['torque_max_error_whole_run_nm']:7.3f} "
                f"{m['torque_rms_error_settled_nm']:7.3f} "
                f"{m['torque_max_error_settled_nm']:7.3f} {m['u_p_saturated_s']:6.2f} "
                f"{m['u_p_rms_v']:7.3f} {m['u_p_increment_rms_v']:8.4f}"
            )
        r = ratios(table, sc)
        if r:
            lines.append(
                f"{'':<16} {DEFAULT_CONTROLLER}/{BASELINE} RMS ratio: after 2 s "
                f"{r['torque_rms_error_nm']:.3f}, whole run "
                f"{r['torque_rms_error_whole_run_nm']:.3f}, "
                f"settled {r['torque_rms_error_settled_nm']:.3f}"
            )
        f = floor_ratios(table, sc)
        if f:
            m = table[BASELINE][sc]
            lines.append(
                f"{'':<16} step floor (each step's size at its first tick, set before it was "
                f"known): after 2 s {m['torque_rms_step_floor_nm']:.3f} = "
                f"{f['torque_rms_error_nm']:.3f} × "
                f"{BASELINE}, whole run {m['torque_rms_step_floor_whole_run_nm']:.3f} = "
                f"{f['torque_rms_error_whole_run_nm']:.3f} × {BASELINE}"
            )
    lines.append("(torque errors in N·m; RMS 2s: after the first 2 s; set: settled window)")
    return "\n".join(lines)


def controller_list(text: str | None, problems: list[str]) -> list[str]:
    """The names of ``--controllers A,B,...`` (all of the registry if not given)."""
    if text is None:
        return list(CONTROLLERS)
    names = [n.strip() for n in text.split(",")]
    for name in names:
        problem = unknown_controller(name)
        if problem is not None:
            problems.append(f"--controllers: {problem}")
    if len(set(names)) != len(names):
        problems.append(f"--controllers: {text!r} names a controller twice")
    return names


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    from tqdm import tqdm

    problems = preflight.outputs(args)
    names = controller_list(args.controllers, problems)
    scenarios: list[Scenario] = []
    for path in args.scenarios:
        sc = preflight.scenario(path, problems)
        if sc is not None:
            scenarios.append(sc)
    if len({sc.name for sc in scenarios}) != len(scenarios):
        problems.append("scenarios: two of them have the same [scenario] name")
    if problems:
        return preflight.refuse("rigctl", problems)
    table: dict[str, dict[str, dict[str, float]]] = {name: {} for name in names}
    results: dict[str, dict[str, SimResult]] = {sc.name: {} for sc in scenarios}
    with tqdm(total=len(names) * len(scenarios), unit="run", disable=None, leave=False) as bar:
        for sc in scenarios:
            for name in names:
                result = simulate(dataclasses.replace(sc, controller_name=name))
                table[name][sc.name] = run_metrics(result)
                results[sc.name][name] = result
                bar.update()
    order = [sc.name for sc in scenarios]
    print(format_table(table, order))
    if args.report:
        doc: dict[str, Any] = {
            "controllers": table,
            "ratios": {
                f"{DEFAULT_CONTROLLER}/{BASELINE}": {sc: ratios(table, sc) for sc in order},
                f"step_floor/{BASELINE}": {sc: floor_ratios(table, sc) for sc in order},
            },
            "scenarios": {sc.name: str(sc.source) for sc in scenarios},
        }
        with writing("--report", args.report):
            args.report.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if args.plot:
        from rigctl.plots import write_overlay

        with writing("--plot", args.plot):
            for sc in order:
                print(f"wrote {write_overlay(results[sc], args.plot / f'compare_{sc}.png')}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        help="the controllers side by side on scenarios (virtual time)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenarios", type=Path, nargs="+", metavar="SCENARIO", help="scenario TOMLs")
    every = ",".join(CONTROLLERS)
    p.add_argument("--controllers", metavar="A,B,...",
                   help=f"controllers to compare (default: all, {every})")  # fmt: skip
    p.add_argument("--report", type=Path, help="write the table here (.json)")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write one overlay PNG per scenario")
    p.set_defaults(func=_run)
