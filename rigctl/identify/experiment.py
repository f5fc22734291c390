"""Identification experiments: the data an experiment (rigctl.identify.plan, what to
command) yields, from the virtual plant or from a recording of any run (a jog of it over
the bus among them).

The default experiment is designed for the model of eq. (9) with only Δp, ω_M and ω_P
measured (docs/identification.md): at every pump speed, first with the motor at its
minimum-displacement stop (u_M ≤ 0, so α_M = ε_M exactly: the known motor coefficient
V_M sin(α_Mmax ε_M) fixes the scale of C_H and J_V), u_P steps of both signs (leakage,
viscous and Coulomb friction) and a chirp (T_uP); then u_M steps at a held u_P (k_M, T_uM).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.profile import shipped_quantisers
from rigctl.identify.plan import Experiment
from rigctl.params import RigParams
from rigctl.recording.reader import Recording, RecordingError
from virtual_rig.plant import HstPlant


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
