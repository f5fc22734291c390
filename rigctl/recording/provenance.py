"""Where a run came from: the TOML texts it was loaded from, its resolved configuration,
the checkout's revision and the versions, as a recording's metadata.

``rigctl.config`` holds the scenario, base, rig and controller TOML texts by their paths
relative to one another; ``rigctl.run`` the git revision, versions, the resolved
configuration and the mode. :func:`rigctl.recording.reader.recorded_scenario` rebuilds
the scenario from them.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import platform
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rigctl.params import Scenario, read_toml

if TYPE_CHECKING:
    from drivers.profile import Profile

ROOT = Path(__file__).resolve().parents[2]


def config_files(scenario_path: Path) -> tuple[str, dict[str, str]]:
    """The files ``load_scenario(scenario_path)`` reads (the scenario, its ``base`` chain,
    the rig and controller files) as (the scenario's name, {name: text}), each named by
    its path relative to the directory that holds them all."""
    chain: list[Path] = []
    rig = controller = None
    path: Path | None = scenario_path
    while path is not None and path.resolve() not in {p.resolve() for p in chain}:
        chain.append(path)
        head = read_toml(path).get("scenario", {})
        rig, controller = rig or head.get("rig"), controller or head.get("controller")
        base = head.get("base")
        path = path.parent / base if isinstance(base, str) else None
    # relative to the top file, with load_scenario's defaults (a base's keys merge into it)
    top = scenario_path.parent
    files = [*chain, top / (rig or "../rig.toml"), top / (controller or "../controller.toml")]
    return _in_one_tree(files)


def profile_files(profile: Profile) -> tuple[str, dict[str, str]]:
    """The rig profile's TOML and its DBC as (the profile's name, {name: text}), in their
    layout relative to the directory that holds both (the profile names its DBC by a
    relative path)."""
    return _in_one_tree([profile.source, profile.dbc])


def _in_one_tree(files: list[Path]) -> tuple[str, dict[str, str]]:
    """The first file's name and every file's text, each named by its path relative to
    the directory that holds them all."""
    resolved = [p.resolve() for p in files]
    common = resolved[0].parent
    while not all(p.is_relative_to(common) for p in resolved):
        common = common.parent
    texts = {p.relative_to(common).as_posix(): p.read_text() for p in resolved}
    return resolved[0].relative_to(common).as_posix(), texts


def resolved_config(scenario: Scenario) -> str:
    """Every value of the scenario as loaded (all but its file path), as canonical JSON."""
    values = dataclasses.asdict(scenario)
    values.pop("source")
    return json.dumps(values, sort_keys=True, default=str)


def _git(*argv: str) -> str:
    done = subprocess.run(["git", "-C", str(ROOT), *argv], capture_output=True, text=True,
                          timeout=10, check=True)  # fmt: skip
    return done.stdout.strip()


def git_revision() -> tuple[str, bool | None]:
    """This checkout's commit and whether tracked files differ from it (None: unknown)."""
    try:
        return _git("rev-parse", "HEAD"), bool(_git("status", "--porcelain", "-uno"))
    except (OSError, subprocess.SubprocessError):
        return "unknown", None


def run_metadata(
    scenario: Scenario, scenario_file: str, lockstep: bool, extra: Mapping[str, str]
) -> dict[str, str]:
    """The ``rigctl.run`` metadata: what replay needs besides the TOML texts, and what a
    reader needs to trust it (revision, versions)."""
    revision, dirty = git_revision()
    return {
        "scenario_file": scenario_file,
        "scenario": scenario.name,
        "t_s_s": repr(scenario.t_s_s),
        "ticks": str(scenario.ticks),
        "lockstep": json.dumps(lockstep),
        "mode": "lockstep" if lockstep else "real time",
        "resolved_config": resolved_config(scenario),
        "git_revision": revision,
        "git_dirty": json.dumps(dirty),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(),
        **extra,
    }
