"""Running the virtual rig and the controller as two processes, as a user does."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from rigctl.params import load_scenario
from rigctl.sim import SimResult, assemble

ROOT = Path(__file__).resolve().parent.parent


def rig_and_controller_script(
    bus: str, scenario: Path, out: Path, *, lockstep: bool, profile: Path | None = None
) -> str:
    """A shell script starting both, the rig first, both on ``profile`` if given; it exits
    with the controller's code."""
    mode = ("--lockstep" if lockstep else "") + (f" --profile {profile}" if profile else "")
    py = sys.executable
    return (
        f"{py} -m virtual_rig.cli --bus {bus} --scenario {scenario} {mode} "
        f"--trace {out}/rig.npz > {out}/rig.log 2>&1 & rig=$!; "
        f"{py} -m rigctl.cli run --bus {bus} --scenario {scenario} {mode} --rig-timeout 60 "
        f"--trace {out}/ctl.npz --report {out}/run.json > {out}/ctl.log 2>&1; code=$?; "
        f"kill -TERM $rig 2>/dev/null; wait $rig; exit $code"
    )


def merged_result(scenario_path: Path, out: Path) -> tuple[SimResult, dict]:
    """The run's two traces as one result (ticks matched), and the controller's report."""
    scenario = load_scenario(scenario_path)
    ctl, rig = np.load(out / "ctl.npz"), np.load(out / "rig.npz")
    ticks = rig["ticks"]
    # real time: the rig logs at each heartbeat; keep the first log of every tick
    _, first = np.unique(ticks, return_index=True)
    plant = np.full((len(ctl["control"]), rig["plant"].shape[1]), np.nan)
    keep = ticks[first] < len(plant)
    plant[ticks[first][keep]] = rig["plant"][first][keep]
    result = assemble(scenario, ctl["control"], plant, ctl["a_closed_loop"],
                      ctl["a_observer_error"], 1.0)  # fmt: skip
    return result, json.loads((out / "run.json").read_text())


def run(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
