"""The SDC factorisations (eq. 15-16, 36-37) reproduce the nonlinear model (eq. 9), the
feedforward inverts the Euler lag (eq. 11-13), and the design model is controllable (eq. 20)."""

import itertools

import numpy as np
import pytest

from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.observer import C_M, observer_model
from rigctl.control.sdc import f_c, sinc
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
    """A_e(x_1) x_e + B_e u of eq. (36)-(37) equals eq. (9) with constant disturbances."""
    for ap, am, dp, om, wp, qu, tu, up, um in random_states(rig):
        x_e = np.array([ap, am, dp, om, qu, tu])
        a_ed, b_ed = observer_model(x_e, wp, T_S, rig)
        dx = ((a_ed - np.eye(6)) @ x_e + b_ed @ np.array([up, um])) / T_S
        truth = hst_vector_field((ap, am, dp, om), up, um, wp, qu, tu, rig)
        np.testing.assert_allclose(dx, [*truth, 0.0, 0.0], rtol=1e-11, atol=1e-9)
        np.testing.assert_array_equal(C_M @ x_e, [dp, om])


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
