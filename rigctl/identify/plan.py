"""An identification experiment's or a jog's plan (configs/identify.toml, configs/jog/):
what to command, pass after pass at each pump speed, within its limits; and the scenario
it runs over the bus (rigctl jog, virtual-rig --jog). Imports nothing of the controller:
the virtual rig reads it too."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rigctl.identify.sequence import Limits, Segment, commands, number, parse_segments
from rigctl.params import (
    CONFIG_DIR,
    T_S_RANGE_S,
    ConfigError,
    Reference,
    Scenario,
    read_toml,
)

DEFAULT_EXPERIMENT = CONFIG_DIR / "identify.toml"


@dataclass(frozen=True)
class Experiment:
    """configs/identify.toml: the sequence, run once at every pump speed, within limits."""

    source: Path
    t_s_s: float
    omega_p_rad_per_s: tuple[float, ...]
    limits: Limits
    segments: tuple[Segment, ...]
    dp_abort_pa: float  # a run on a rig stops (servos to safe values) beyond this |Δp|

    def commands(self) -> np.ndarray:
        """(ticks, 3): u_P, u_M, ω_P of the whole experiment, pass after pass."""
        passes = []
        for omega_p in self.omega_p_rad_per_s:
            u = commands(self.segments, self.t_s_s, self.limits, start=(0.0, 0.0))
            passes.append(np.column_stack((u, np.full(len(u), omega_p))))
        return np.vstack(passes)


def _required(table: dict[str, Any], key: str, where: str, problems: list[str],
              lo: float, hi: float) -> float:  # fmt: skip
    value = number(table, key, where, problems, lo, hi, required=True)
    return math.nan if value is None else value


def load_experiment(path: Path = DEFAULT_EXPERIMENT) -> Experiment:
    """Read an experiment TOML; one ConfigError listing every problem as file:key."""
    data = read_toml(path)
    problems: list[str] = []
    for key in sorted(data.keys() - {"experiment", "limits", "segment"}):
        problems.append(f"{path}:{key}: unknown table (experiment, limits, segment)")
    head, lim = data.get("experiment", {}), data.get("limits", {})
    where, lw = f"{path}:experiment", f"{path}:limits"
    t_s = _required(head, "t_s", where, problems, *T_S_RANGE_S)
    speeds = head.get("omega_p_rad_per_s")
    if not (isinstance(speeds, list) and speeds and all(
            isinstance(w, int | float) and not isinstance(w, bool) and 1.0 <= w <= 400.0
            for w in speeds)):  # fmt: skip
        problems.append(f"{where}.omega_p_rad_per_s: {speeds!r} is not a list of pump speeds "
                        "in [1, 400] rad/s")  # fmt: skip
        speeds = []
    limits = Limits(
        u_p_max_v=_required(lim, "u_p_max_v", lw, problems, 0.0, 10.0),
        u_m_min_v=_required(lim, "u_m_min_v", lw, problems, -10.0, 10.0),
        u_m_max_v=_required(lim, "u_m_max_v", lw, problems, -10.0, 10.0),
        u_p_rate_v_per_s=_required(lim, "u_p_rate_v_per_s", lw, problems, 1e-3, 1e4),
        u_m_rate_v_per_s=_required(lim, "u_m_rate_v_per_s", lw, problems, 1e-3, 1e4),
    )
    if limits.u_m_min_v > limits.u_m_max_v:
        problems.append(f"{lw}.u_m_min_v: {limits.u_m_min_v:g} is above u_m_max_v")
    dp_abort = _required(lim, "dp_abort_pa", lw, problems, 1e5, 4.5e7)
    try:
        segments = parse_segments(data.get("segment"), f"{path}:segment")
    except ConfigError as exc:
        problems += exc.problems
        segments = ()
    if problems:
        raise ConfigError(*problems)
    return Experiment(path, t_s, tuple(float(w) for w in speeds), limits, segments, dp_abort)


def jog_scenario(base: Scenario, exp: Experiment) -> tuple[Scenario, np.ndarray]:
    """The scenario a jog of ``exp`` runs (``base``'s rig, weights, safety, plant, seed
    and faults; the sequence's tick, duration and pump speeds) and its (ticks, 2)
    commands u_P, u_M [V]."""
    u = exp.commands()
    t_s = exp.t_s_s
    # the pump speed of each pass, changing within one tick between passes
    knots, values = [0.0], [float(u[0, 2])]
    for k in np.flatnonzero(np.diff(u[:, 2])) + 1:
        knots += [(k - 1) * t_s, k * t_s]
        values += [float(u[k - 1, 2]), float(u[k, 2])]
    p = base.model
    # the motor angle the first u_M holds: the rig's start and the safe u_M until the
    # observer's first plausible estimate
    alpha_m0 = min(max(float(u[0, 1]) * p.k_m_per_v, p.eps_m), 1.0)
    scenario = dataclasses.replace(
        base,
        name=f"jog {exp.source.stem}",
        duration_s=len(u) * t_s,
        t_s_s=t_s,
        alpha_m_ref=Reference.constant(alpha_m0),
        tau_m_ref_nm=Reference.constant(0.0),
        omega_p_rad_per_s=Reference(tuple(knots), tuple(values)),
        controller_name="jog",
    )
    return scenario, u[:, :2]


def passes(exp: Experiment) -> list[tuple[float, float]]:
    """(start [s], ω_P [rad/s]) of each pass of the sequence."""
    n = len(exp.commands()) // len(exp.omega_p_rad_per_s)
    return [(i * n * exp.t_s_s, w) for i, w in enumerate(exp.omega_p_rad_per_s)]
