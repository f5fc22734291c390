"""SDRE PI state feedback for the motor torque, eq. (14)-(25).

Design model (15): x = [α_P, Δp], u = u_P, y = f_c(α_M) Δp = motor torque, extended by the
integral of the tracking error w, eq. (17)-(19), and discretised by explicit Euler (21).
At every tick the SPD matrices are evaluated at the current estimate and the DARE (23) is
re-solved for the gain (24); the law is (25). The lumped disturbance v of eq. (14) is left
to the disturbance compensation (disturbance.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control import _feedback
from rigctl.control.dare import BatchDareTracker, DareTracker
from rigctl.control.sdc import FLOATS, MathOps, f_c, f_pump

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


class DesignModel(NamedTuple):
    """Euler-discretised design matrices at one operating point, eq. (15), (19), (21), (27)."""

    a_d: np.ndarray  # I + T_s A                      (2, 2)
    b_d: np.ndarray  # T_s b                          (2,)
    e_d: np.ndarray  # T_s e                          (2,)
    c: np.ndarray  # [0, f_c(α_M)]                    (2,)
    a_wd: np.ndarray  # I + T_s A_w                    (3, 3)
    b_wd: np.ndarray  # T_s b_w                        (3,)


def design_model(
    alpha_p: float, alpha_m: float, omega_p: float, t_s: float, p: RigParams,
    ops: MathOps = FLOATS,
) -> DesignModel:  # fmt: skip
    """Eq. (15)/(16) for A, b, e, c; eq. (19) for the integral extension; eq. (21) Euler
    (for floats, or with ``ops`` ARRAYS for (B,) arrays: each matrix gains a leading B).
    A_d and b_d are views into A_wd and b_wd. The matrices are the compiled kernel's
    (rigctl/control/_feedback.pyx), which the controller's tick runs."""
    a_wd, b_wd, e_d, c = _feedback.design(f_pump(alpha_p, omega_p, p, ops), f_c(alpha_m, p, ops),
                                          t_s, _feedback.pack(p))  # fmt: skip
    return DesignModel(a_wd[..., :2, :2], b_wd[..., :2], e_d, c, a_wd, b_wd)


def feedback_kernel(
    weights: ControllerParams,
    t_s_s: float,
    riccati: DareTracker | BatchDareTracker | None,
    solved: Sequence[int],
    fixed: np.ndarray,
) -> _feedback.FeedbackKernel:
    """The compiled design tick of B feedbacks: member i's gain solved by member
    ``solved[i]`` of ``riccati``'s trackers, or where ``solved[i]`` < 0 the row
    ``fixed[i]``, in the Bryson-scaled coordinates x = S x_s, S = diag(dev)."""
    s = np.array([weights.dev_alpha_p, weights.dev_dp_pa, weights.dev_w_nm_s])
    return _feedback.FeedbackKernel(
        t_s_s,
        s[None, :] / s[:, None],  # S^-1 A S element-wise
        weights.dev_u_fb_v / s,  # S^-1 b dev_u; K = dev_u K_s S^-1
        None if riccati is None else riccati.trackers,
        weights.dare_tol if riccati is None else riccati.tol,
        solved,
        fixed,
    )


def controllability_matrix(a_w: np.ndarray, b_w: np.ndarray) -> np.ndarray:
    """Kalman's controllability matrix [b_w, A_w b_w, A_w² b_w] of eq. (20).

    (The printed eq. (20) mixes in c_w; its condition, full rank point-wise, is this one.)
    """
    return np.column_stack((b_w, a_w @ b_w, a_w @ a_w @ b_w))


class SdrePiFeedback:
    """Eq. (22)-(25) with the integral state w of eq. (17), updated by Euler as in (21).

    The DARE is solved in coordinates scaled by the Bryson deviations (Q = I, R = 1 there),
    which leaves the gain unchanged and keeps the Riccati matrix well conditioned. The
    design's tick (the model, the gain, the compensation coefficients) runs compiled in
    ``kernel`` (rigctl/control/_feedback.pyx).
    """

    def __init__(self, weights: ControllerParams, t_s_s: float) -> None:
        self._t_s = t_s_s
        self.riccati = DareTracker(
            np.eye(3), np.eye(1), tol=weights.dare_tol, max_iter=weights.dare_max_iter
        )
        self.kernel = feedback_kernel(weights, t_s_s, self.riccati, [0], np.zeros((1, 3)))
        self.w_nm_s = 0.0

    def gain(self, m: DesignModel) -> np.ndarray:
        """k_w of eq. (24) for the design model at this tick (warm-started DARE (23))."""
        return self.kernel.gain(m.a_wd, m.b_wd)

    def control(
        self,
        k_w: Sequence[float],
        alpha_p: float,
        dp_pa: float,
        dp_ref_pa: float,
        alpha_p_ref: float = 0.0,
        u_ref_v: float = 0.0,
    ) -> float:
        """Eq. (25) about a reference state x_r = [α_P,r, Δp_r] and input u_r:

            u_FB = u_r - k_w' [α_P - α_P,r, Δp - Δp_r, w].

        x_r = 0, u_r = 0 is the paper's law as printed. Δp_r = r / f_c(α_M), the pressure
        at which y = r, lets the proportional part act on the reference at once instead of
        through the integral only: the type-1 servo of eq. (25) alone lags a torque ramp by
        its closed-loop time constant (see configs/controller.toml). α_P,r and u_r are the
        rest of the state and input along a shaped reference (rigctl/control/reference.py).
        """
        return u_ref_v - (
            k_w[0] * (alpha_p - alpha_p_ref) + k_w[1] * (dp_pa - dp_ref_pa) + k_w[2] * self.w_nm_s
        )

    def integrate(
        self, torque_ref_nm: float, torque_nm: float, saturation: int = 0, k_w_w: float = 0.0
    ) -> bool:
        """Eq. (17) by Euler, the last row of (21): w(k+1) = w(k) + T_s (r(k) - y(k)),
        with conditional integration as anti-windup (not in the paper).

        ``saturation`` is the side (+1 or -1) at which u_P sat at its limit this tick, 0 if
        it did not; ``k_w_w`` the gain k_w3 of w in this tick's law. While saturated, a step
        that would drive u_FB = ... - k_w3 w further into that side is skipped: the
        integral keeps what it held when the limit was reached, the value of the last
        reachable operating point, and resumes as soon as the error turns or the command
        leaves the limit. Returns whether it integrated.
        """
        step = self._t_s * (torque_ref_nm - torque_nm)
        if saturation and -k_w_w * step * saturation > 0.0:
            return False
        self.w_nm_s += step
        return True
