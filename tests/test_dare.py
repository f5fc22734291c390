"""DARE (eq. 23-24, docs/paper.md slip 3) and its dual (eq. 41-42, docs/paper.md slip 4) against python-control."""

import control
import numpy as np
import pytest

from rigctl.control.dare import DareError, residual, solve_dare
from rigctl.control.observer import C_M, SdreObserver, observer_model
from rigctl.control.sdre_pi import SdrePiFeedback, design_model

T_S = 0.05


def operating_points(rig, n=12, seed=3):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (
            rng.uniform(-0.9, 0.9),
            rng.uniform(rig.eps_m, 1.0),
            rng.uniform(0, 2.5e7),
            rng.uniform(0, 150),
            rng.uniform(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s),
        )


def test_feedback_gain_equals_dlqr(rig, paper):
    """k_w of eq. (24) from the scaled, warm-started solve = control.dlqr on the raw matrices."""
    w = paper.controller
    fb = SdrePiFeedback(w, T_S)
    for ap, am, _, _, wp in operating_points(rig):
        m = design_model(ap, am, wp, T_S, rig)
        k_w = fb.gain(m)
        k_ref, _, _ = control.dlqr(m.a_wd, m.b_wd[:, None], np.diag(w.q_feedback()), w.r_feedback())
        np.testing.assert_allclose(k_w, k_ref[0], rtol=1e-7)


def test_observer_gain_equals_dual_dlqr(rig, paper):
    """H of eq. (42), predictor form: dlqr on (A_ed', C_m') gives K = H' and P_e, and the
    filter gain of the corrected estimate is M = P_e C'(R_e + C P_e C')^-1."""
    w = paper.controller
    x0 = np.zeros(6)
    obs = SdreObserver(rig, w, T_S, x0)
    r_e = np.diag(w.r_observer())
    for ap, am, dp, om, wp in operating_points(rig):
        a_ed, _ = observer_model(np.array([ap, am, dp, om, 0, 0]), wp, T_S, rig)
        h, m = obs.gains(a_ed)
        k_ref, p_e, _ = control.dlqr(a_ed.T, C_M.T, np.diag(w.q_observer()), r_e)
        np.testing.assert_allclose(h, k_ref.T, rtol=1e-6, atol=1e-14)
        m_ref = p_e @ C_M.T @ np.linalg.inv(r_e + C_M @ p_e @ C_M.T)
        np.testing.assert_allclose(m, m_ref, rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(a_ed @ m, h, rtol=1e-9, atol=1e-14)
        assert np.abs(np.linalg.eigvals(a_ed - h @ C_M)).max() < 1.0


@pytest.mark.parametrize("warm", [False, True])
def test_residual_below_1e_9(rig, paper, warm):
    w = paper.controller
    s = np.array([w.dev_alpha_p, w.dev_dp_pa, w.dev_w_nm_s])
    p_prev = None
    for ap, am, _, _, wp in operating_points(rig, n=20):
        m = design_model(ap, am, wp, T_S, rig)
        a = m.a_wd * (s[None, :] / s[:, None])
        b = (m.b_wd * (w.dev_u_fb_v / s))[:, None]
        sol = solve_dare(a, b, np.eye(3), np.eye(1), p_prev)
        assert residual(a, b, np.eye(3), np.eye(1), sol.p) <= 1e-9
        assert np.linalg.eigvalsh(sol.p)[0] > 0
        assert np.abs(np.linalg.eigvals(a - b @ sol.k)).max() < 1.0
        if warm:
            p_prev = sol.p


def test_warm_start_converges_in_few_newton_steps(rig, paper):
    """Small changes between ticks: Newton from the last solution, not the cold fallback."""
    w = paper.controller
    s = np.array([w.dev_alpha_p, w.dev_dp_pa, w.dev_w_nm_s])

    def scaled(ap):
        m = design_model(ap, 0.8, 150.0, T_S, rig)
        return m.a_wd * (s[None, :] / s[:, None]), (m.b_wd * (w.dev_u_fb_v / s))[:, None]

    a, b = scaled(0.30)
    cold = solve_dare(a, b, np.eye(3), np.eye(1))
    assert not cold.warm
    a2, b2 = scaled(0.301)
    warm = solve_dare(a2, b2, np.eye(3), np.eye(1), cold.p)
    assert warm.warm and warm.iterations <= 3
    assert residual(a2, b2, np.eye(3), np.eye(1), warm.p) <= 1e-9


@pytest.mark.parametrize(
    ("p0", "warm_allowed"),
    [(np.zeros((2, 2)), True), (np.full((2, 2), np.nan), False)],
    ids=["gain-not-stabilising", "not-finite"],
)
def test_bad_warm_start_still_gives_the_stabilising_solution(p0, warm_allowed):
    a = np.array([[1.2, 1.0], [0.0, 0.9]])  # K = 0 (from P = 0) leaves the 1.2 mode unstable
    b = np.array([[0.0], [1.0]])
    sol = solve_dare(a, b, np.eye(2), np.eye(1), p0=p0)
    assert sol.warm is False or warm_allowed
    assert residual(a, b, np.eye(2), np.eye(1), sol.p) <= 1e-9
    assert np.abs(np.linalg.eigvals(a - b @ sol.k)).max() < 1.0
    assert np.linalg.eigvalsh(sol.p)[0] > 0


def test_unstabilisable_pair_raises():
    a = np.diag([1.5, 0.5])  # the unstable mode is not reachable from b
    b = np.array([[0.0], [1.0]])
    with pytest.raises(DareError):
        solve_dare(a, b, np.eye(2), np.eye(1))
