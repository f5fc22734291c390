"""Dynamic disturbance compensation, eq. (27)-(31).

With A_c = A_d - b_d k' (eq. 27), G_b(z) = c'(zI - A_c)^-1 b_d and G_e(z) = c'(zI - A_c)^-1 e_d
share their denominator, so the ideal compensator (29) is the ratio of their numerators.
For the 2-state design model c' adj(zI - A) x = (c'x) z + c'(A - tr(A) I) x (Cayley-Hamilton),
and c'b_d = 0: G_b has relative degree 2, G_e relative degree 1 (ERRATA 6), so

    U_DC(z) = -G_e(z)/G_b(z) V(z) = (k_V1 z + k_V0) V(z),
    k_V1 = -c'e_d / n_b,   k_V0 = -c'(A_c - tr(A_c) I) e_d / n_b,   n_b = c'(A_c - tr(A_c) I) b_d.

Delayed one step to be causal this is eq. (31): u_DC(k) = k_V1 v(k) + k_V0 v(k-1).
The coefficients are computed in the design's compiled tick (rigctl/control/_feedback.pyx,
``_compensation``), with the gain they depend on.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rigctl.control.sdc import FLOATS, MathOps

if TYPE_CHECKING:
    from rigctl.params import RigParams


def lumped_disturbance(
    alpha_m: float, omega_m: float, q_u: float, p: RigParams, ops: MathOps = FLOATS
) -> float:
    """v of eq. (14)/(15): -2 V_M ω_M sin(α_Mmax α_M) - q_U, in m³/s."""
    return -2.0 * p.v_m_m3_per_rad * omega_m * ops.sin(p.alpha_m_max_rad * alpha_m) - q_u


class DisturbanceCompensator:
    """Eq. (31), holding v(k-1); before the first tick v(k-1) is taken equal to v(k)."""

    def __init__(self) -> None:
        self.v_prev: float | None = None  # v(k-1), the compensator's memory

    def step(self, v: float, k_v1: float, k_v0: float) -> float:
        v_prev = v if self.v_prev is None else self.v_prev
        self.v_prev = v
        return k_v1 * v + k_v0 * v_prev
