"""SDRE state and disturbance observer, eq. (33)-(42).

x_e = [α_P, α_M, Δp, ω_M, q_U, τ_U] (33), measured y_m = [Δp, ω_M] = C_m x_e (34). The SPD
system matrix (36) with the coefficients (37) makes A_e(x_1) x_e the exact nonlinear
vector field of eq. (9) for constant disturbances, so the observer propagates the
nonlinear model (ERRATA 5). It is discretised as eq. (38) by explicit Euler, but for the
actuator lags and their path into Δp, which are discretised exactly (see observer_model);
the observer is (39) in predictor form; its gain H solves the dual (filter) Riccati
equation (41)-(42) per ERRATA 4:  P_e = A P_e A' - A P_e C'(R_e + C P_e C')^-1 C P_e A' + Q_e,
H = A P_e C'(R_e + C P_e C')^-1, with A = A_ed, C = C_m.

The laws get the estimate corrected by this tick's measurement (a departure from Fig. 6,
which feeds them the prediction x̂(k) of eq. (39)): x̂(k|k) = x̂(k) + M (y_m(k) - C_m x̂(k))
with the filter gain M = P_e C'(R_e + C P_e C')^-1 of the same Riccati solution (H = A_ed M);
the observer's own recursion, the prediction x̂(k+1), is eq. (39) unchanged.
Why: the prediction carries the last command's effect on Δp through the model's pump path
(k_P, T_uP, C_H); the measurement reaches the laws only a tick later, through H. With the
pump path 1.7x stronger and faster than the model (C_H -25 %, T_uP -25 %, k_P +25 %), the
integral (17) and the feedback (25), closed through that prediction, formed a 4.2 Hz mode,
ρ up to 1.12 at α_M = 1, ω_P = 190 rad/s (rigctl.analysis.full_loop: at one such corner's
top torque, ρ 1.10, an observer that knew T_uP alone brought it to 0.93; the design model
and the compensation given the whole plant, only to 1.007). On x̂(k|k) they act on this
tick's measured Δp, and all 512 corners of the ±25 % box keep ρ <= 0.97
(scripts/mismatch_corners.py).

One known input is added to the disturbance model (a departure from eq. 33, which holds
q_U constant): the leakage of eq. (43), q_U = λ Δp with the model's λ, moves with Δp, so
each step adds λ (Δp̂(k+1) - Δp̂(k)) to q̂_U and the random walk carries only what λ
misses. Without it q̂_U lags every move of Δp by the random walk's time constant
(~0.5 s): the torque lags a shaped step or an S-ramp, the integral (17) fills, and the
overshoot it returns took 1.3 s to settle at ω_P = 100 rad/s (α_M = 0.3, 5 -> 10 N·m).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control.dare import DareTracker
from rigctl.control.sdc import FLOATS, MathOps, f_2, f_3, f_pump
from rigctl.names import DP, OMEGA_M, Q_U

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams

C_M = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])  # eq. (34)


def observer_model(
    x_e: np.ndarray, omega_p: float, t_s: float, p: RigParams, ops: MathOps = FLOATS
) -> tuple[np.ndarray, np.ndarray]:
    """A_ed and B_ed of eq. (36)-(38), the SDC coefficients (37) frozen over the step
    (for x_e (6,), or (B, 6) with ``ops`` ARRAYS: (B, 6, 6) and (B, 6, 2)).

    The rows α_P, α_M and Δp are the exact zero-order-hold discretisation of (36): the lags
    of eq. (7) decay by e^(-T_s/T_u), and Δp integrates the pump and motor flows f_1 α_P(t),
    f_2 α_M(t) along the angles' travel within the step, so a command moves Δp already at
    the next sample. The rows ω_M, q_U, τ_U are explicit Euler as printed, I + T_s A_e(x_1).

    Why not Euler throughout (a departure from eq. 38): Euler lets u_P reach Δp only two
    samples later and overstates the swashplate's one-step gain T_s k_P/T_uP by 27 % over
    k_P (1 - e^(-T_s/T_uP)). The Δp that a command moves within its own step (0.9 MPa per
    volt at ω_P = 190 rad/s) then comes back as innovation, and q̂_U and α̂_P, fed to the
    compensation (31) and the feedback (25), turn it into a 5.6 Hz mode that is unstable at
    α_M = 1, ω_P >= 185 rad/s and high torque (rigctl.analysis.full_loop shows it).
    """
    alpha_p, alpha_m, _, omega_m = ops.entries(x_e[..., :4])
    # the lags of eq. (7) over the step: 1 - e^(-T_s/T_u) (expm1: exact for small T_s too),
    # and ∫ e^(-t/T_u) dt, which weighs the pump and motor flows' SDC into Δp
    gain_p, gain_m = -ops.expm1(-t_s / p.t_up_s), -ops.expm1(-t_s / p.t_um_s)
    mean_p, mean_m = p.t_up_s * gain_p, p.t_um_s * gain_m
    f_1, f_2_ = f_pump(alpha_p, omega_p, p, ops), f_2(alpha_m, omega_m, p, ops)
    lead = x_e.shape[:-1]
    a = ops.array(
        (
            (1.0 - gain_p, 0.0, 0.0, 0.0, 0.0, 0.0),
            (0.0, 1.0 - gain_m, 0.0, 0.0, 0.0, 0.0),
            (f_1 * mean_p, f_2_ * mean_m, 1.0, 0.0, -t_s / p.c_h_m3_per_pa, 0.0),
            (0.0, 0.0, t_s * f_3(alpha_m, p, ops), 1.0 - t_s * p.d_v_nm_s_per_rad / p.j_v_kg_m2,
             0.0, -t_s / p.j_v_kg_m2),
            (0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
            (0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
        ),
        lead,
    )  # fmt: skip
    b = ops.array(
        (
            (p.k_p_per_v * gain_p, 0.0),
            (0.0, p.k_m_per_v * gain_m),
            # the angles' travel to k u within the step, into Δp
            (f_1 * p.k_p_per_v * (t_s - mean_p), f_2_ * p.k_m_per_v * (t_s - mean_m)),
            (0.0, 0.0),
            (0.0, 0.0),
            (0.0, 0.0),
        ),
        lead,
    )
    return a, b


def leakage_change(dp_change_pa: float, p: RigParams) -> float:
    """The known input to q̂_U over one step (m³/s): the leakage of eq. (43), λ Δp with the
    model's λ, follows Δp, so the random walk of (33) carries only what λ misses."""
    return p.leak_m3_per_s_pa * dp_change_pa


class Correction(NamedTuple):
    """One tick's measurement update: the corrected estimate and the step it was made in."""

    x_hat: np.ndarray  # x̂(k|k) = x̂(k) + M (y_m(k) - C_m x̂(k)), the estimate the laws use
    innovation: np.ndarray  # y_m(k) - C_m x̂(k)
    a_ed: np.ndarray  # A_ed at the prediction x̂(k), eq. (38)
    b_ed: np.ndarray  # B_ed likewise
    h: np.ndarray  # H = A_ed M of eq. (42)


class SdreObserver:
    """Eq. (39) in two calls a tick: ``correct`` takes the measurement and gives the laws
    x̂(k|k) (module docstring); ``predict`` takes the command and advances the prediction,
    x̂(k+1) = A_ed x̂(k) + B_ed u(k) + H (y_m(k) - C_m x̂(k)), and adds the leakage's known
    change λ (Δp̂(k+1) - Δp̂(k)) to q̂_U.

    ``x_hat`` is the prediction x̂(k) of the current tick's state from the data up to the
    last tick: the observer's memory. The DARE is solved in coordinates scaled by the
    process and measurement standard deviations (Q_e = I, R_e = I there), which leaves H
    and M unchanged.
    """

    def __init__(
        self, p: RigParams, weights: ControllerParams, t_s_s: float, x_hat0: np.ndarray
    ) -> None:
        self._p = p
        self._t_s = t_s_s
        s = np.sqrt(weights.q_observer(t_s_s))  # x = S x_s, S = diag(σ)
        t = np.sqrt(weights.r_observer())  # y = T y_s, T = diag(σ_meas)
        self._similarity = s[None, :] / s[:, None]  # S^-1 A S element-wise
        self._c_scaled = (C_M * s[None, :] / t[:, None]).T  # (T^-1 C S)'
        self._h_scale = s[:, None] / t[None, :]  # H = S H_s T^-1, M = S M_s T^-1
        self.riccati = DareTracker(
            np.eye(6), np.eye(2), tol=weights.dare_tol, max_iter=weights.dare_max_iter
        )
        self.x_hat = np.array(x_hat0, dtype=float)

    def gains(self, a_ed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """H of eq. (42) (predictor form, ERRATA 4) and the filter gain
        M = P_e C'(R_e + C P_e C')^-1, H = A_ed M, from the warm-started dual DARE (41)."""
        sol = self.riccati.solve((a_ed * self._similarity).T, self._c_scaled)
        return sol.k.T * self._h_scale, sol.m.T * self._h_scale

    def correct(self, y_m: np.ndarray, omega_p: float) -> Correction:
        """x̂(k|k) from the prediction x̂(k) and this tick's measurement y_m(k)."""
        a_ed, b_ed = observer_model(self.x_hat, omega_p, self._t_s, self._p)
        h, m = self.gains(a_ed)
        innovation = y_m - self.x_hat[DP : OMEGA_M + 1]
        return Correction(self.x_hat + m.dot(innovation), innovation, a_ed, b_ed, h)

    def predict(self, c: Correction, u: np.ndarray) -> np.ndarray:
        """Advance the estimate to x̂(k+1) by eq. (39); returns A_ed - H C_m of this step."""
        x_next = c.a_ed.dot(self.x_hat) + c.b_ed.dot(u) + c.h.dot(c.innovation)
        x_next[Q_U] += leakage_change(x_next[DP] - self.x_hat[DP], self._p)
        self.x_hat = x_next
        return c.a_ed - c.h.dot(C_M)
