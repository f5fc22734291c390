"""Disturbance compensation (eq. 27-31): the coefficients cancel the disturbance path."""

import control
import numpy as np

from rigctl.control import _feedback
from rigctl.control.disturbance import DisturbanceCompensator
from rigctl.control.sdc import f_c, f_pump
from rigctl.control.sdre_pi import SdrePiFeedback, design_model

T_S = 0.05


def degree(coefficients: np.ndarray) -> int:
    """Polynomial degree, ignoring leading coefficients at round-off level."""
    c = np.asarray(coefficients, dtype=float)
    significant = np.nonzero(np.abs(c) > 1e-12 * np.abs(c).max())[0]
    return len(c) - 1 - significant[0]


def test_compensation_cancels_disturbance_path(rig, paper):
    """Eq. (28): G_b(z) (k_V1 z + k_V0) + G_e(z) = 0, with G_b, G_e built by python-control."""
    fb = SdrePiFeedback(paper.controller, T_S)
    rng = np.random.default_rng(5)
    z = np.exp(1j * np.linspace(0.01, np.pi, 25))  # points on the unit circle
    for _ in range(10):
        ap, am = rng.uniform(-0.9, 0.9), rng.uniform(rig.eps_m, 1.0)
        wp = rng.uniform(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s)
        m = design_model(ap, am, wp, T_S, rig)
        k_w, k_v1, k_v0, _ = fb.kernel.tick_one(f_pump(ap, wp, rig), f_c(am, rig),
                                                _feedback.pack(rig), True)  # fmt: skip
        k = k_w[:2]
        a_c = m.a_d - np.outer(m.b_d, k)  # eq. (27)
        g_b = control.ss2tf(control.ss(a_c, m.b_d[:, None], m.c[None, :], 0, T_S))
        g_e = control.ss2tf(control.ss(a_c, m.e_d[:, None], m.c[None, :], 0, T_S))
        lhs = g_b(z) * (k_v1 * z + k_v0) + g_e(z)
        assert np.abs(lhs).max() <= 1e-9 * np.abs(g_e(z)).max()
        # and the coefficients are the ones the paper's structure implies (docs/paper.md, slip 6):
        # G_b has no finite zeros, G_e one, so -G_e/G_b is first order in z
        assert degree(g_b.num[0][0]) == 0
        assert degree(g_e.num[0][0]) == 1
        assert degree(g_b.den[0][0]) == 2


def test_compensation_law_is_eq31():
    dc = DisturbanceCompensator()
    assert dc.step(2.0, 3.0, 5.0) == 3.0 * 2.0 + 5.0 * 2.0  # v(k-1) := v(k) at the first tick
    assert dc.step(7.0, 3.0, 5.0) == 3.0 * 7.0 + 5.0 * 2.0
