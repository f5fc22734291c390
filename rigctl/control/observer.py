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

The tick runs compiled (rigctl/control/_observer.pyx), for one observer and for a batch:
the matrices of (36)-(38), the solve of (41), the gains, x̂(k|k) and (39). The SDC
coefficients (37) it takes are rigctl.control.sdc's, which the design model uses too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control import _observer
from rigctl.control.dare import BatchDareTracker, DareTracker
from rigctl.control.sdc import FLOATS, MathOps, f_2, f_3, f_pump

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams

C_M = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])  # eq. (34)


def sdc_coefficients(
    x_e: np.ndarray, omega_p: float, p: RigParams, ops: MathOps = FLOATS
) -> tuple[float, float, float]:
    """f_1, f_2, f_3 of eq. (37) at x_e (6,), or (B, 6) with ``ops`` ARRAYS ((B,) each)."""
    alpha_p, alpha_m, _, omega_m = ops.entries(x_e[..., :4])
    return f_pump(alpha_p, omega_p, p, ops), f_2(alpha_m, omega_m, p, ops), f_3(alpha_m, p, ops)


def observer_model(
    x_e: np.ndarray, omega_p: float, t_s: float, p: RigParams, ops: MathOps = FLOATS
) -> tuple[np.ndarray, np.ndarray]:
    """A_ed and B_ed of eq. (36)-(38), the SDC coefficients (37) frozen over the step
    (for x_e (6,), or (B, 6) with ``ops`` ARRAYS: (B, 6, 6) and (B, 6, 2)); the matrices
    are the compiled kernel's (rigctl/control/_observer.pyx), which the observer's tick runs.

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
    return _observer.model(*sdc_coefficients(x_e, omega_p, p, ops), t_s, _observer.pack(p))


class Correction(NamedTuple):
    """One tick's measurement update."""

    x_hat: np.ndarray  # x̂(k|k) = x̂(k) + M (y_m(k) - C_m x̂(k)), the estimate the laws use
    h: np.ndarray  # H = A_ed M of eq. (42), the gain of the step


class SdreObserver:
    """Eq. (39) in two calls a tick: ``correct`` takes the measurement and gives the laws
    x̂(k|k) (module docstring); ``predict`` takes the command and advances the prediction,
    x̂(k+1) = A_ed x̂(k) + B_ed u(k) + H (y_m(k) - C_m x̂(k)), and adds the leakage's known
    change λ (Δp̂(k+1) - Δp̂(k)) to q̂_U (eq. 43's q_U = λ Δp with the model's λ).

    ``x_hat`` is the prediction x̂(k) of the current tick's state from the data up to the
    last tick: the observer's memory. The DARE is solved in coordinates scaled by the
    process and measurement standard deviations (Q_e = I, R_e = I there), which leaves H
    and M unchanged. The tick runs compiled (rigctl/control/_observer.pyx: why, there); a
    batch of observers (rigctl.control.batch) runs the same C per member.
    """

    def __init__(
        self, p: RigParams, weights: ControllerParams, t_s_s: float, x_hat0: np.ndarray
    ) -> None:
        self._p, self._t_s = p, t_s_s
        self.riccati = DareTracker(
            np.eye(6), np.eye(2), tol=weights.dare_tol, max_iter=weights.dare_max_iter
        )
        self._kernel = observer_kernel(p, weights, t_s_s, self.riccati, np.atleast_2d(x_hat0))

    @property
    def x_hat(self) -> np.ndarray:
        return self._kernel.x_hat[0]

    @x_hat.setter
    def x_hat(self, value: np.ndarray) -> None:
        self._kernel.x_hat = np.atleast_2d(value)

    def gains(self, a_ed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """H of eq. (42) (predictor form, ERRATA 4) and the filter gain
        M = P_e C'(R_e + C P_e C')^-1, H = A_ed M, from the warm-started dual DARE (41)."""
        return self._kernel.gains(a_ed)

    def correct(self, y_m: tuple[float, float], omega_p: float) -> Correction:
        """x̂(k|k) from the prediction x̂(k) and this tick's measurement y_m(k) = (Δp, ω_M)."""
        x_hat, h = self._kernel.correct_one(*y_m, *sdc_coefficients(self.x_hat, omega_p, self._p))
        return Correction(x_hat, h)

    def riccati_problem(self, omega_p: float) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the scaled dual DARE (41) that ``correct`` at ``omega_p`` solves next,
        changing nothing (its solution: ``riccati.last`` after it)."""
        return self._kernel.riccati_problem(*sdc_coefficients(self.x_hat, omega_p, self._p))

    def predict(self, u_p_v: float, u_m_v: float) -> np.ndarray:
        """Advance the estimate to x̂(k+1) by eq. (39) with this tick's command, after
        ``correct``; returns A_ed - H C_m of this step."""
        return self._kernel.predict_one(u_p_v, u_m_v)


def observer_kernel(
    p: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    riccati: DareTracker | BatchDareTracker,
    x_hat0: np.ndarray,
) -> _observer.ObserverKernel:
    """The compiled tick of B observers on ``p`` (fields floats or (B,) arrays) from x̂0
    (B, 6), solving the dual DARE (41) with ``riccati``'s trackers in the coordinates
    scaled by the process and measurement deviations: x = S x_s, y = T y_s."""
    s = np.sqrt(weights.q_observer(t_s_s))  # S = diag(σ)
    t = np.sqrt(weights.r_observer())  # T = diag(σ_meas)
    return _observer.ObserverKernel(
        _observer.pack(p),
        t_s_s,
        s[None, :] / s[:, None],  # S^-1 A S element-wise
        (C_M * s[None, :] / t[:, None]).T,  # (T^-1 C S)'
        s[:, None] / t[None, :],  # H = S H_s T^-1, M = S M_s T^-1
        riccati.trackers,
        riccati.tol,
        x_hat0,
    )
