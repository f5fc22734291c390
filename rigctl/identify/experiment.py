"""Identification experiments: what to command (configs/identify.toml), and the data an
experiment yields, from the virtual plant or from a recording of any run.

The default experiment is designed for the model of eq. (9) with only Δp, ω_M and ω_P
measured (docs/identification.md): at every pump speed, first with the motor at its
minimum-displacement stop (u_M ≤ 0, so α_M = ε_M exactly: the known motor coefficient
V_M sin(α_Mmax ε_M) fixes the scale of C_H and J_V), u_P steps of both signs (leakage,
viscous and Coulomb friction) and a chirp (T_uP); then u_M steps at a held u_P (k_M, T_uM).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.profile import shipped_quantisers
from rigctl.identify.sequence import Limits, Segment, commands, number, parse_segments
from rigctl.params import CONFIG_DIR, T_S_RANGE_S, ConfigError, RigParams, read_toml
from rigctl.recording.reader import Recording, RecordingError
from virtual_rig.plant import HstPlant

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


@dataclass(frozen=True)
class IdentData:
    """An experiment's samples, one a tick: the commands sent at tick k (held until
    k + 1) and what was measured at tick k, before them."""

    source: str
    t_s_s: float
    u_p_v: np.ndarray
    u_m_v: np.ndarray
    omega_p_rad_per_s: np.ndarray
    dp_pa: np.ndarray
    omega_m_rad_per_s: np.ndarray

    @property
    def samples(self) -> int:
        return len(self.dp_pa)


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


def run_on_plant(exp: Experiment, plant_params: RigParams, seed: int) -> IdentData:
    """The experiment on the virtual plant in virtual time: its sensors (with their noise)
    and commands quantised by the DBC, as over the bus."""
    q = shipped_quantisers()
    u = exp.commands()
    # at rest, each servo at the position its first command holds
    first = (u[0, 0] * plant_params.k_p_per_v, u[0, 1] * plant_params.k_m_per_v)
    x0 = (min(max(first[0], -1.0), 1.0), min(max(first[1], plant_params.eps_m), 1.0), 0.0, 0.0)
    plant = HstPlant(plant_params, x0, seed=seed)
    rows = np.empty((len(u), 5))
    for k, (u_p, u_m, omega_p) in enumerate(u):
        dp, om = plant.measure()
        sent = (q.u_p_v(u_p), q.u_m_v(u_m))
        rows[k] = (*sent, q.omega_p_rad_per_s(omega_p), q.dp_pa(dp), q.omega_m_rad_per_s(om))
        plant.step(sent[0], sent[1], omega_p, exp.t_s_s)
    return IdentData(f"{exp.source} on the virtual plant (seed {seed})", exp.t_s_s,
                     *rows.T)  # fmt: skip


def from_recording(rec: Recording, t_s_s: float) -> IdentData:
    """A recording's ticks (any run: closed-loop, jog, an experiment) as identification
    data; RecordingError if its ticks are not one contiguous run."""
    ticks = rec.ticks
    if len(ticks) < 20:
        raise RecordingError(f"{rec.path}: {len(ticks)} ticks, too few to identify from")
    numbers = np.array([t["tick"] for t in ticks])
    gaps = np.flatnonzero(np.diff(numbers) != 1)
    if gaps.size:
        k = int(gaps[0])
        raise RecordingError(f"{rec.path}: ticks jump from {numbers[k]} to {numbers[k + 1]}: "
                             "identification needs one contiguous run")  # fmt: skip
    cols = ("u_p_sent_v", "u_m_sent_v", "omega_p_rad_per_s", "dp_pa", "omega_m_rad_per_s")
    rows = np.array([[t[c] for c in cols] for t in ticks], dtype=float)
    if not np.isfinite(rows).all():
        k = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
        raise RecordingError(f"{rec.path}: tick {numbers[k]} has a value that is not finite")
    return IdentData(str(rec.path), t_s_s, *rows.T)
