"""The nonlinear HST plant: eq. (9) with the disturbance models of eq. (43).

State order x = [α_P, α_M, Δp, ω_M], the order of the observer's eq. (33) (eq. 9 lists
α_M first). Integration is classical Runge-Kutta 4 at a fixed step of at most
``MAX_SUBSTEP_S`` between controller ticks, with the commands and the pump speed held.

Why 10 ms: the fastest modes of the substitute rig (configs/rig.toml) are the Coulomb
friction near zero speed, d/dω [7 tanh(ω/0.1)] / (1.1 J_V) ≈ 42 1/s, the actuator lags
1/T_u = 10 1/s, and the hydraulic resonance ω_h ≤ 4 rad/s. At h = 10 ms, λh ≈ 0.42 for the
stiffest mode, where RK4's amplification factor matches e^(λh) to 2e-4, and ω_h h ≈ 0.04.
tests/test_plant.py checks a scenario against a ten times finer step.

The equations and the step are compiled (virtual_rig/_plant.pyx): one text for a plant of
floats and for a batch of parameter sets (rigctl sim's batch, rigctl identify's fit).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from virtual_rig._plant import PlantParams, derivative, disturbances, torque_nm, vector_field
from virtual_rig._plant import integrate as _integrate

if TYPE_CHECKING:
    from rigctl.params import RigParams

__all__ = ["MAX_SUBSTEP_S", "NOISE_BLOCK", "HstPlant", "PlantParams", "State", "derivative",
           "disturbances", "initial_plant_state", "integrate", "plant_row", "torque_nm",
           "vector_field"]  # fmt: skip


MAX_SUBSTEP_S = 0.01
NOISE_BLOCK = 512  # the sensors' noise pairs drawn at once: one call, not one a tick

State = tuple[float, float, float, float]


def integrate(
    x: State, u_p: float, u_m: float, omega_p: float, dt: float, p: RigParams | PlantParams,
    max_substep_s: float = MAX_SUBSTEP_S,
) -> State:  # fmt: skip
    """x after dt with the inputs held (zero-order hold): RK4 at fixed substeps of at
    most max_substep_s, the displacement units held at their mechanical stops (below
    eq. 7). Floats or 1-D arrays (a batch), as virtual_rig._plant takes them."""
    return _integrate(x, u_p, u_m, omega_p, dt, p, max_substep_s)


def initial_plant_state(alpha_m0: float) -> State:
    """The rig at rest: no pressure, motor still, swashplate neutral, motor at its angle."""
    return (0.0, alpha_m0, 0.0, 0.0)


class HstPlant:
    """The rig's hydraulics and mechanics, with its end stops and noisy sensors."""

    def __init__(
        self, p: RigParams, x0: State, seed: int, max_substep_s: float = MAX_SUBSTEP_S
    ) -> None:
        self.p = p
        self.x: State = x0
        self._packed = PlantParams(p)
        self._max_substep_s = max_substep_s
        self._rng = np.random.default_rng(seed)
        self._noise: list[list[float]] = []
        self._drawn = 0

    def step(self, u_p: float, u_m: float, omega_p: float, dt: float) -> None:
        """Advance by dt with the inputs held (zero-order hold): :func:`integrate`."""
        self.x = _integrate(self.x, u_p, u_m, omega_p, dt, self._packed, self._max_substep_s)

    def torque_nm(self) -> float:
        """The motor's hydraulic torque V_M sin(α_Mmax α_M) Δp, the controlled output."""
        return torque_nm(self.x, self._packed)

    def disturbances(self, omega_p: float) -> tuple[float, float]:
        """The true (q_U, τ_U) of eq. (43) now, for comparison with the observer."""
        return disturbances(self.x, omega_p, self._packed)

    def measure(self) -> tuple[float, float]:
        """Δp and ω_M with additive white sensor noise from the seeded generator: the
        generator's pairs in order, drawn NOISE_BLOCK at a time (the same stream)."""
        if self._drawn == len(self._noise):
            self._noise, self._drawn = self._rng.standard_normal((NOISE_BLOCK, 2)).tolist(), 0
        n_dp, n_om = self._noise[self._drawn]
        self._drawn += 1
        return (
            self.x[2] + self.p.dp_noise_pa * n_dp,
            self.x[3] + self.p.omega_m_noise_rad_per_s * n_om,
        )


def plant_row(plant: HstPlant, omega_p: float) -> tuple[float, ...]:
    """PLANT_COLUMNS (rigctl.names) of the plant's present state."""
    return (omega_p, plant.torque_nm(), *plant.x, *plant.disturbances(omega_p))
