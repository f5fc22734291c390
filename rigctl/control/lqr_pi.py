"""Fixed-gain LQR-PI: the PI state feedback of eq. (25) with one gain, designed once.

The design is eq. (22)-(24) at a single nominal operating point instead of at every tick:
the Euler design model (21) with its integral extension (19) at α_P = 0, α_M and ω_P at
the middle of the rig's envelope, the same Bryson weights as the SDRE design
(``[feedback]`` of the controller config), and the DARE solved once by SciPy
(``scipy.linalg.solve_discrete_are``), not by the runtime's own solver. The law, its
reference state, the integral (17) with its anti-windup and the observer that supplies
α̂_P and Δp̂ are those of the full structure; there is no disturbance compensation (31):
the integral alone takes the lumped disturbance v of eq. (14).
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING

import numpy as np

from rigctl.control.sdre_pi import SdrePiFeedback, design_model, feedback_kernel

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


def nominal_point(p: RigParams) -> tuple[float, float, float]:
    """(α_P, α_M, ω_P) of the design: swashplate neutral, the middle of [ε_M, 1] and of
    the pump-speed envelope."""
    return 0.0, 0.5 * (p.eps_m + 1.0), 0.5 * (p.omega_p_min_rad_per_s + p.omega_p_max_rad_per_s)


class FixedGainFeedback(SdrePiFeedback):
    """SdrePiFeedback whose gain k_w of eq. (24) is solved once at ``nominal_point``."""

    def __init__(self, model: RigParams, weights: ControllerParams, t_s_s: float) -> None:
        super().__init__(weights, t_s_s)
        self.k_w = lqr_gain(model, weights, t_s_s)
        # the fixed k_w, whatever the operating point: the design tick's member 0 not solved
        self.kernel = feedback_kernel(weights, t_s_s, None, [-1], self.k_w[None, :])


@cache
def lqr_gain(model: RigParams, weights: ControllerParams, t_s_s: float) -> np.ndarray:
    """k_w of eq. (24) at ``nominal_point``: Q = diag(1/dev²), R = 1/dev_u² (eq. 22),
    solved in the Bryson-scaled coordinates (Q = I, R = 1 there) by SciPy's DARE."""
    from scipy.linalg import solve_discrete_are

    m = design_model(*nominal_point(model), t_s_s, model)
    s = np.array([weights.dev_alpha_p, weights.dev_dp_pa, weights.dev_w_nm_s])
    a_s = m.a_wd * (s[None, :] / s[:, None])  # S^-1 A S
    b_s = (m.b_wd * weights.dev_u_fb_v / s)[:, None]  # S^-1 b dev_u
    p_s = solve_discrete_are(a_s, b_s, np.eye(3), np.eye(1))
    k_s = np.linalg.solve(np.eye(1) + b_s.T @ p_s @ b_s, b_s.T @ p_s @ a_s)[0]
    k_w = k_s * weights.dev_u_fb_v / s  # K = dev_u K_s S^-1
    k_w.setflags(write=False)
    return k_w
