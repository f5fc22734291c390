"""The nonlinear HST plant: eq. (9) with the disturbance models of eq. (43).

State order x = [α_P, α_M, Δp, ω_M], the order of the observer's eq. (33) (eq. 9 lists
α_M first). Integration is classical Runge-Kutta 4 at a fixed step of at most
``MAX_SUBSTEP_S`` between controller ticks, with the commands and the pump speed held.

Why 10 ms: the fastest modes of the substitute rig (configs/rig.toml) are the Coulomb
friction near zero speed, d/dω [7 tanh(ω/0.1)] / (1.1 J_V) ≈ 42 1/s, the actuator lags
1/T_u = 10 1/s, and the hydraulic resonance ω_h ≤ 4 rad/s. At h = 10 ms, λh ≈ 0.42 for the
stiffest mode, where RK4's amplification factor matches e^(λh) to 2e-4, and ω_h h ≈ 0.04.
tests/test_plant.py checks a scenario against a ten times finer step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from rigctl.params import RigParams

MAX_SUBSTEP_S = 0.01

State = tuple[float, float, float, float]


class Ops(NamedTuple):
    """The functions the model needs, for plain floats (the virtual rig) or for numpy
    arrays (rigctl identify integrates a batch of parameter sets at once, a RigParams
    whose fields hold arrays): one eq. (9), two number types."""

    sin: Callable[[Any], Any]
    tan: Callable[[Any], Any]
    tanh: Callable[[Any], Any]
    clip: Callable[[Any, Any, Any], Any]


SCALAR = Ops(math.sin, math.tan, math.tanh, lambda v, lo, hi: min(max(v, lo), hi))
ARRAY = Ops(np.sin, np.tan, np.tanh, np.clip)


# For a batch of runs that must equal their one-by-one runs to the last bit (rigctl sim's
# batch): numpy's tanh, a SIMD approximation, rounds otherwise than the math module's
# (a third of the arguments differ in the last bit); sin and tan round alike.
def _math_tanh(x: np.ndarray) -> np.ndarray:
    return np.fromiter(map(math.tanh, x.ravel().tolist()), float, x.size).reshape(x.shape)


EXACT_ARRAY = Ops(np.sin, np.tan, _math_tanh, np.clip)


def hst_vector_field(
    x: State, u_p: float, u_m: float, omega_p: float, q_u: float, tau_u: float, p: RigParams,
    ops: Ops = SCALAR,
) -> State:  # fmt: skip
    """Eq. (9), with the lag gains as in eq. (7).

    docs/paper.md, slip 1: the pump lag uses k_P/T_uP with u_P, the motor lag k_M/T_uM with u_M.
    """
    alpha_p, alpha_m, dp, omega_m = x
    sin_m = ops.sin(p.alpha_m_max_rad * alpha_m)
    return (
        (p.k_p_per_v * u_p - alpha_p) / p.t_up_s,
        (p.k_m_per_v * u_m - alpha_m) / p.t_um_s,
        (
            2.0 * p.v_p_m3_per_rad * ops.tan(p.alpha_p_max_rad * alpha_p) * omega_p
            - 2.0 * p.v_m_m3_per_rad * sin_m * omega_m
            - q_u
        )
        / p.c_h_m3_per_pa,
        (p.v_m_m3_per_rad * sin_m * dp - p.d_v_nm_s_per_rad * omega_m - tau_u) / p.j_v_kg_m2,
    )


def leakage_m3_per_s(dp: float, p: RigParams) -> float:
    """q_U of eq. (43): 1e-12 Δp in the paper, the coefficient being leak_m3_per_s_pa."""
    return p.leak_m3_per_s_pa * dp


def friction_nm(omega_m: float, p: RigParams, ops: Ops = SCALAR) -> float:
    """The non-inertial part of τ_U in eq. (43): 7 tanh(ω_M / 0.1) N·m in the paper."""
    return p.coulomb_nm * ops.tanh(omega_m / p.coulomb_omega_rad_per_s)


def plant_derivative(
    x: State, u_p: float, u_m: float, omega_p: float, p: RigParams, ops: Ops = SCALAR
) -> State:
    """Eq. (9) closed with eq. (43).

    τ_U = 0.1 J_V dω_M/dt + τ_f contains the acceleration itself, so it is solved
    algebraically, not lagged: eq. (9)'s last row with τ_U = τ_f, divided by (1 + 0.1).
    """
    q_u, tau_f = leakage_m3_per_s(x[2], p), friction_nm(x[3], p, ops)
    d = hst_vector_field(x, u_p, u_m, omega_p, q_u, tau_f, p, ops)
    return d[0], d[1], d[2], d[3] / (1.0 + p.tau_u_inertia_ratio)


def integrate(
    x: State, u_p: float, u_m: float, omega_p: float, dt: float, p: RigParams,
    max_substep_s: float = MAX_SUBSTEP_S, ops: Ops = SCALAR,
) -> State:  # fmt: skip
    """x after dt with the inputs held (zero-order hold): RK4 at fixed substeps of at
    most max_substep_s, the displacement units held at their mechanical stops (below
    eq. 7)."""
    n = max(1, math.ceil(dt / max_substep_s - 1e-9))
    h = dt / n
    g = h / 6.0
    for _ in range(n):
        k1 = plant_derivative(x, u_p, u_m, omega_p, p, ops)
        k2 = plant_derivative(_axpy(x, 0.5 * h, k1), u_p, u_m, omega_p, p, ops)
        k3 = plant_derivative(_axpy(x, 0.5 * h, k2), u_p, u_m, omega_p, p, ops)
        k4 = plant_derivative(_axpy(x, h, k3), u_p, u_m, omega_p, p, ops)
        x = (
            ops.clip(x[0] + g * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]), -1.0, 1.0),
            ops.clip(x[1] + g * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]), p.eps_m, 1.0),
            x[2] + g * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]),
            x[3] + g * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3]),
        )
    return x


def torque_nm(x: State, p: RigParams, ops: Ops = SCALAR) -> float:
    """The motor's hydraulic torque V_M sin(α_Mmax α_M) Δp in state x."""
    return p.v_m_m3_per_rad * ops.sin(p.alpha_m_max_rad * x[1]) * x[2]


def disturbances(x: State, omega_p: float, p: RigParams, ops: Ops = SCALAR) -> tuple[float, float]:
    """The true (q_U, τ_U) of eq. (43) in state x."""
    # dω_M/dt does not depend on the servo inputs, so any held input will do
    omega_dot = plant_derivative(x, 0.0, 0.0, omega_p, p, ops)[3]
    tau_u = p.tau_u_inertia_ratio * p.j_v_kg_m2 * omega_dot + friction_nm(x[3], p, ops)
    return leakage_m3_per_s(x[2], p), tau_u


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
        self._max_substep_s = max_substep_s
        self._rng = np.random.default_rng(seed)

    def step(self, u_p: float, u_m: float, omega_p: float, dt: float) -> None:
        """Advance by dt with the inputs held (zero-order hold): :func:`integrate`."""
        self.x = integrate(self.x, u_p, u_m, omega_p, dt, self.p, self._max_substep_s)

    def torque_nm(self) -> float:
        """The motor's hydraulic torque V_M sin(α_Mmax α_M) Δp, the controlled output."""
        return torque_nm(self.x, self.p)

    def disturbances(self, omega_p: float) -> tuple[float, float]:
        """The true (q_U, τ_U) of eq. (43) now, for comparison with the observer."""
        return disturbances(self.x, omega_p, self.p)

    def measure(self) -> tuple[float, float]:
        """Δp and ω_M with additive white sensor noise from the seeded generator."""
        n_dp, n_om = self._rng.standard_normal(2)
        return (
            self.x[2] + self.p.dp_noise_pa * float(n_dp),
            self.x[3] + self.p.omega_m_noise_rad_per_s * float(n_om),
        )


def _axpy(x: State, a: float, d: State) -> State:
    return (x[0] + a * d[0], x[1] + a * d[1], x[2] + a * d[2], x[3] + a * d[3])


def plant_row(plant: HstPlant, omega_p: float) -> tuple[float, ...]:
    """PLANT_COLUMNS (rigctl.names) of the plant's present state."""
    return (omega_p, plant.torque_nm(), *plant.x, *plant.disturbances(omega_p))
