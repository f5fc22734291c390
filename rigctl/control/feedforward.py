"""Feedforward control of the motor bent-axis angle, eq. (10)-(13)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rigctl.params import RigParams


class BentAxisFeedforward:
    """Eq. (13): the inverse of the Euler-discretised lag (11), shifted one step to be causal,

        u_M(k) = T_uM/(T_s k_M) α_M,d(k) - (T_uM/(T_s k_M) - 1/k_M) α_M,d(k-1).

    Applied to the Euler model (11) it gives α_M(k+1) = α_M,d(k) exactly.
    """

    def __init__(self, p: RigParams, t_s_s: float, alpha_m_ref0: float) -> None:
        self._gain_now = p.t_um_s / (t_s_s * p.k_m_per_v)
        self._gain_prev = self._gain_now - 1.0 / p.k_m_per_v
        self._alpha_ref_prev = alpha_m_ref0  # start as if the reference had been held

    def step(self, alpha_m_ref: float) -> float:
        u_m = self._gain_now * alpha_m_ref - self._gain_prev * self._alpha_ref_prev
        self._alpha_ref_prev = alpha_m_ref
        return u_m
