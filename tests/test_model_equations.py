"""The SDC factorisations (eq. 15-16, 36-37) reproduce the nonlinear model (eq. 9), the
feedforward inverts the Euler lag (eq. 11-13), and the design model is controllable (eq. 20)."""

import itertools

import numpy as np
import pytest
import scipy.linalg

from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.observer import C_M, observer_model
from rigctl.control.sdc import f_c, f_pump, sinc
from rigctl.control.sdre_pi import controllability_matrix, design_model
from virtual_rig.plant import hst_vector_field

T_S = 0.05


def random_states(rig, n=200, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (
            rng.uniform(-0.99, 0.99),  # α_P
            rng.uniform(rig.eps_m, 1.0),  # α_M
            rng.uniform(-rig.dp_max_pa, rig.dp_max_pa),
            rng.uniform(rig.omega_m_min_rad_per_s, rig.omega_m_max_rad_per_s),
            rng.uniform(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s),
            rng.uniform(-5e-5, 5e-5),  # q_U
            rng.uniform(-20, 20),  # τ_U
            rng.uniform(-10, 10),  # u_P
            rng.uniform(-10, 10),  # u_M
        )


def test_sinc_is_unnormalised():
    assert sinc(0.0) == 1.0
    assert sinc(0.3) == pytest.approx(np.sin(0.3) / 0.3, rel=1e-15)
    assert sinc(0.3) != pytest.approx(np.sinc(0.3))  # ERRATA 2: not numpy's normalised sinc


def test_controller_design_model_equals_vector_field(rig):
    """(A x + b u + e v) of eq. (15) with f, f_c of eq. (16) equals rows α_P, Δp of eq. (9)."""
    for ap, am, dp, om, wp, qu, tu, up, um in random_states(rig):
        m = design_model(ap, am, wp, T_S, rig)
        x = np.array([ap, dp])
        v = -2 * rig.v_m_m3_per_rad * om * np.sin(rig.alpha_m_max_rad * am) - qu
        dx = ((m.a_d - np.eye(2)) @ x + m.b_d * up + m.e_d * v) / T_S
        truth = hst_vector_field((ap, am, dp, om), up, um, wp, qu, tu, rig)
        np.testing.assert_allclose(dx, [truth[0], truth[2]], rtol=1e-12, atol=1e-9)
        assert m.c @ x == pytest.approx(rig.v_m_m3_per_rad * np.sin(rig.alpha_m_max_rad * am) * dp)


def test_observer_model_equals_vector_field(rig):
    """A_e(x_1) x_e + B_e u of eq. (36)-(37) equals eq. (9) with constant disturbances: the
    discrete (A_ed, B_ed) of eq. (38) tend to I + T_s A_e, T_s B_e as T_s -> 0, and the
    rows ω_M, q_U, τ_U are that Euler step at any T_s."""
    for ap, am, dp, om, wp, qu, tu, up, um in random_states(rig):
        x_e = np.array([ap, am, dp, om, qu, tu])
        u = np.array([up, um])
        truth = hst_vector_field((ap, am, dp, om), up, um, wp, qu, tu, rig)
        a_ed, b_ed = observer_model(x_e, wp, 1e-9, rig)
        dx = ((a_ed - np.eye(6)) @ x_e + b_ed @ u) / 1e-9  # the rows discretised exactly
        terms = (np.abs(a_ed - np.eye(6)) @ np.abs(x_e) + np.abs(b_ed) @ np.abs(u)) / 1e-9
        assert (np.abs(dx[:3] - truth[:3]) <= 1e-6 * terms[:3]).all()
        a_ed, b_ed = observer_model(x_e, wp, T_S, rig)
        dx = ((a_ed - np.eye(6)) @ x_e + b_ed @ u) / T_S
        np.testing.assert_allclose(dx[3:], [truth[3], 0.0, 0.0], rtol=1e-11, atol=1e-9)
        np.testing.assert_array_equal(C_M @ x_e, [dp, om])


def test_observer_lags_and_pressure_are_the_exact_zero_order_hold(rig):
    """Rows α_P, α_M, Δp of (A_ed, B_ed) are the matrix exponential of the frozen SDC system
    (36) on [α_P, α_M, Δp] with u_P, u_M and q_U held over the step (ω_M, τ_U do not enter)."""
    for ap, am, dp, om, wp, qu, tu, _, _ in random_states(rig, n=50):
        x_e = np.array([ap, am, dp, om, qu, tu])
        a_c = np.zeros((3, 3))
        a_c[0, 0], a_c[1, 1] = -1 / rig.t_up_s, -1 / rig.t_um_s
        a_c[2, 0] = f_pump(ap, wp, rig)
        x_m = rig.alpha_m_max_rad * am
        a_c[2, 1] = (
            -2 * rig.v_m_m3_per_rad * om * sinc(x_m) * rig.alpha_m_max_rad / rig.c_h_m3_per_pa
        )
        b_c = np.array([[rig.k_p_per_v / rig.t_up_s, 0, 0], [0, rig.k_m_per_v / rig.t_um_s, 0],
                        [0, 0, -1 / rig.c_h_m3_per_pa]])  # fmt: skip
        s = np.array([1.0, 1.0, 1e7])  # Δp in 10 MPa: expm of a well-scaled matrix
        m = np.zeros((6, 6))
        m[:3, :3] = a_c * s[None, :] / s[:, None] * T_S
        m[:3, 3:] = b_c / s[:, None] * T_S
        e = scipy.linalg.expm(m)
        phi, gamma = e[:3, :3] * s[:, None] / s[None, :], e[:3, 3:] * s[:, None]
        a_ed, b_ed = observer_model(x_e, wp, T_S, rig)
        np.testing.assert_allclose(a_ed[:3, :3], phi, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b_ed[:3], gamma[:, :2], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a_ed[:3, 4], gamma[:, 2], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(a_ed[:3, [3, 5]], 0.0)


def test_feedforward_inverts_the_euler_lag_exactly(rig):
    """Eq. (13) applied to the Euler model (11) gives α_M(k+1) = α_M,d(k)."""
    rng = np.random.default_rng(1)
    refs = rng.uniform(rig.eps_m, 1.0, 100)
    ff = BentAxisFeedforward(rig, T_S, refs[0])
    alpha = refs[0]
    for ref in refs:
        u = ff.step(ref)
        alpha = (1 - T_S / rig.t_um_s) * alpha + T_S * rig.k_m_per_v / rig.t_um_s * u  # (11)
        assert alpha == pytest.approx(ref, abs=1e-12)


def test_controllability_over_the_operating_range(rig):
    """Eq. (20): the extended pair (A_w, b_w) is controllable point-wise for ω_P > 0, α_M >= ε_M."""
    grid = itertools.product(
        np.linspace(-0.95, 0.95, 9),
        np.linspace(rig.eps_m, 1.0, 7),
        np.linspace(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s, 5),
    )
    for ap, am, wp in grid:
        m = design_model(ap, am, wp, T_S, rig)
        a_w = (m.a_wd - np.eye(3)) / T_S
        b_w = m.b_wd / T_S
        q_c = controllability_matrix(a_w, b_w)
        # scale-free test: full rank with singular values well away from round-off
        s = np.linalg.svd(q_c / np.abs(q_c).max(axis=1, keepdims=True), compute_uv=False)
        assert s[-1] / s[0] > 1e-12, (ap, am, wp)
        assert f_c(am, rig) > 0


def test_controllability_is_lost_without_pump_speed(rig):
    """At ω_P = 0 the swashplate has no effect on Δp: the criterion must detect it."""
    m = design_model(0.3, 0.8, 0.0, T_S, rig)
    q_c = controllability_matrix((m.a_wd - np.eye(3)) / T_S, m.b_wd / T_S)
    assert np.linalg.matrix_rank(q_c) < 3
