"""The SDC factorisations (eq. 15-16, 36-37) reproduce the nonlinear model (eq. 9), the
feedforward inverts the Euler lag (eq. 11-13), the design model is controllable (eq. 20);
the torque reference generator and the integral's anti-windup do what they claim."""

import dataclasses
import itertools

import numpy as np
import pytest
import scipy.linalg
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.observer import C_M, observer_model
from rigctl.control.reference import (
    RateLimits,
    ShapedReference,
    TorqueReferenceGenerator,
    rate_limits,
    reference_state,
)
from rigctl.control.sdc import f_c, f_pump, sinc
from rigctl.control.sdre_pi import SdrePiFeedback, controllability_matrix, design_model
from rigctl.params import Reference
from virtual_rig.plant import vector_field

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
    assert sinc(0.3) != pytest.approx(np.sinc(0.3))  # slip 2: not numpy's normalised sinc


def test_controller_design_model_equals_vector_field(rig):
    """(A x + b u + e v) of eq. (15) with f, f_c of eq. (16) equals rows α_P, Δp of eq. (9)."""
    for ap, am, dp, om, wp, qu, tu, up, um in random_states(rig):
        m = design_model(ap, am, wp, T_S, rig)
        x = np.array([ap, dp])
        v = -2 * rig.v_m_m3_per_rad * om * np.sin(rig.alpha_m_max_rad * am) - qu
        dx = ((m.a_d - np.eye(2)) @ x + m.b_d * up + m.e_d * v) / T_S
        truth = vector_field((ap, am, dp, om), up, um, wp, qu, tu, rig)
        np.testing.assert_allclose(dx, [truth[0], truth[2]], rtol=1e-12, atol=1e-9)
        assert m.c @ x == pytest.approx(rig.v_m_m3_per_rad * np.sin(rig.alpha_m_max_rad * am) * dp)


def test_observer_model_equals_vector_field(rig):
    """A_e(x_1) x_e + B_e u of eq. (36)-(37) equals eq. (9) with constant disturbances: the
    discrete (A_ed, B_ed) of eq. (38) tend to I + T_s A_e, T_s B_e as T_s -> 0, and the
    rows ω_M, q_U, τ_U are that Euler step at any T_s."""
    for ap, am, dp, om, wp, qu, tu, up, um in random_states(rig):
        x_e = np.array([ap, am, dp, om, qu, tu])
        u = np.array([up, um])
        truth = vector_field((ap, am, dp, om), up, um, wp, qu, tu, rig)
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


# ------------------------------------------------- reference generator and anti-windup


def test_generator_passes_a_followable_reference_unchanged(paper):
    """A smooth reference within the limits (1 s S-ramps, the jerk of a 35 N·m one is
    2100 N·m/s³) is passed tick for tick, its rates those of the reference."""
    w = paper.controller
    limits = RateLimits(-2000.0, 2000.0, 5000.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        knots = np.cumsum(rng.uniform(1.0, 3.0, 6))
        ref = Reference(tuple(knots), tuple(rng.uniform(5.0, 45.0, 6)))
        gen = TorqueReferenceGenerator(w, T_S, ref(0.0))
        t = np.arange(0.0, knots[-1] + 1.0, T_S)
        shaped = [gen.step(ref(x), limits) for x in t]
        np.testing.assert_array_equal([s.tau_nm for s in shaped], [ref(x) for x in t])
        slope = np.gradient([ref(x) for x in t], t)
        assert np.abs([s.rate_nm_per_s for s in shaped] - slope).max() <= 0.05 * np.abs(slope).max()


@settings(max_examples=200, deadline=None)
@given(
    start=st.floats(0.0, 60.0),
    target=st.floats(0.0, 60.0),
    rate_lo=st.floats(-3000.0, -5.0),
    rate_hi=st.floats(5.0, 3000.0),
    accel=st.floats(50.0, 20000.0),
    time_constant=st.floats(0.05, 0.5),
)
@example(start=0.0, target=0.5, rate_lo=-5.0, rate_hi=12.0, accel=217.0, time_constant=0.25)
def test_generator_moves_to_a_step_within_its_limits_without_overshoot(
    paper, start, target, rate_lo, rate_hi, accel, time_constant
):
    w = dataclasses.replace(paper.controller, ref_time_constant_s=time_constant)
    limits = RateLimits(rate_lo, rate_hi, accel)
    gen = TorqueReferenceGenerator(w, T_S, start)
    gen.step(start, limits)  # held: locked on it
    out = [gen.step(target, limits) for _ in range(2000)]
    tau = np.array([s.tau_nm for s in out])
    beyond = (tau - target) * np.sign(target - start)
    assert beyond.max(initial=0.0) <= 1e-9 + 1e-6 * abs(target - start)
    assert all(-accel - 1e-9 <= s.accel_nm_per_s2 <= accel + 1e-9 for s in out)
    assert all(rate_lo - 1e-9 <= s.rate_nm_per_s <= rate_hi + 1e-9 for s in out)
    assert tau[-1] == target  # locked on the new level


def test_reference_state_moves_the_zoh_servo_as_shaped(rig):
    """u_r holds α_P on α_P,r + T_s dα_P,r/dt after one tick of the exact servo lag (7),
    and α_P,r delivers the shaped rate through the pump term of eq. (16)."""
    rng = np.random.default_rng(5)
    lag = np.exp(-T_S / rig.t_up_s)
    for _ in range(100):
        shaped = ShapedReference(*rng.uniform([0, -300, -3000], [50, 300, 3000]))
        alpha_m, alpha_p = rng.uniform(rig.eps_m, 1.0), rng.uniform(-0.5, 0.5)
        fc, f = f_c(alpha_m, rig), f_pump(alpha_p, rng.uniform(100, 190), rig)
        ref = reference_state(shaped, fc, f, T_S, rig)
        after = lag * ref.alpha_p + (1 - lag) * rig.k_p_per_v * ref.u_v
        rate_of_alpha = shaped.accel_nm_per_s2 / (fc * f)
        assert after == pytest.approx(ref.alpha_p + T_S * rate_of_alpha, rel=1e-12, abs=1e-15)
        assert fc * f * ref.alpha_p == pytest.approx(shaped.rate_nm_per_s, rel=1e-12)
        assert fc * ref.dp_pa == pytest.approx(shaped.tau_nm, rel=1e-12)


def test_rate_limits_are_the_pump_flow_left_over(paper, rig):
    w = paper.controller
    fc, omega_p = f_c(0.8, rig), 150.0
    q = 2 * rig.v_p_m3_per_rad * np.tan(rig.alpha_p_max_rad * (1 - w.ref_alpha_p_margin)) * omega_p
    motor = -0.3 * q  # v: the motor takes 30 % of that flow
    lim = rate_limits(fc, 1.0, omega_p, motor, rig, w)
    assert lim.rate_hi_nm_per_s == pytest.approx(fc / rig.c_h_m3_per_pa * 0.7 * q)
    assert lim.rate_lo_nm_per_s == pytest.approx(-fc / rig.c_h_m3_per_pa * 1.3 * q)
    assert rate_limits(fc, 1.0, omega_p, -2 * q, rig, w).rate_hi_nm_per_s == 0.0  # never < 0


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-2.0, 2.0),
    st.floats(-300.0, 300.0),
    st.floats(-1e-3, 1e-3),
    st.floats(-1e13, 1e13),
    st.floats(-100.0, 100.0),
    st.floats(-100.0, 100.0),
)
def test_rate_limits_and_generator_for_any_sign_of_the_estimates(
    paper, rig, alpha_m, omega_p, v, f, r_nm, tau0_nm
):
    """An observer far off its rig can give α̂_M < 0 or ω_P < 0 (a property test found a
    math domain error there): the limits stay ordered, the acceleration bound a magnitude,
    and the generator a finite step."""
    w = paper.controller
    lim = rate_limits(f_c(alpha_m, rig), f, omega_p, v, rig, w)
    assert lim.rate_lo_nm_per_s <= 0.0 <= lim.rate_hi_nm_per_s
    assert lim.accel_max_nm_per_s2 >= 0.0
    gen = TorqueReferenceGenerator(w, T_S, tau0_nm)
    for _ in range(3):
        shaped = gen.step(r_nm, lim)
        assert np.isfinite(shaped).all()


@pytest.mark.parametrize(("saturation", "error", "k_w_w", "integrates"), [
    (0, 1.0, 2.0, True), (0, -1.0, 2.0, True),
    # u_FB = ... - k_w3 w: a positive error with k_w3 > 0 lowers u, a negative one raises it
    (1, 1.0, 2.0, True), (1, -1.0, 2.0, False), (-1, 1.0, 2.0, False), (-1, -1.0, 2.0, True),
    (1, -1.0, -2.0, True), (1, 1.0, -2.0, False),
])  # fmt: skip
def test_integral_is_held_only_while_it_would_push_further_into_the_limit(
    paper, saturation, error, k_w_w, integrates
):
    fb = SdrePiFeedback(paper.controller, T_S)
    assert fb.integrate(10.0 + error, 10.0, saturation, k_w_w) is integrates
    assert fb.w_nm_s == (T_S * error if integrates else 0.0)
