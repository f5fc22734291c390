"""DARE (eq. 23-24, docs/paper.md slip 3) and its dual (eq. 41-42, docs/paper.md slip 4) against python-control."""

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are

from rigctl.control import _riccati
from rigctl.control.dare import RESIDUAL_BOUND, DareError, residual, solve_dare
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


@pytest.mark.parametrize("t_s", [T_S, 0.01, 0.001])
def test_observer_gain_equals_dual_dlqr(rig, paper, t_s):
    """H of eq. (42), predictor form: dlqr on (A_ed', C_m') gives K = H' and P_e, and the
    filter gain of the corrected estimate is M = P_e C'(R_e + C P_e C')^-1; at any T_s with
    the process noise configured per 50 ms step scaled to it (a random walk's variance
    grows with time: Q_e T_s / 50 ms), the measurement noise per sample as configured."""
    w = paper.controller
    x0 = np.zeros(6)
    obs = SdreObserver(rig, w, t_s, x0)
    r_e = np.diag(w.r_observer())
    q_e = np.diag(w.q_observer(0.05)) * (t_s / 0.05)
    # the shorter T_s, the nearer 1 the random walks' poles and the worse conditioned the
    # gain: both solvers, each within its residual, differ by 1e-6 at 10 ms and at 1 ms by
    # 8e-6, but for entries ~1e-10 of their column's largest (2e-4 there)
    rtol = 1e-6 if t_s == T_S else 3e-5

    def assert_gain_close(actual, desired):
        atol = 1e-14 if t_s == T_S else 1e-9 * np.abs(desired).max(axis=0)
        assert np.all(np.abs(actual - desired) <= rtol * np.abs(desired) + atol), (actual, desired)

    for ap, am, dp, om, wp in operating_points(rig):
        a_ed, _ = observer_model(np.array([ap, am, dp, om, 0, 0]), wp, t_s, rig)
        h, m = obs.gains(a_ed)
        k_ref, p_e, _ = control.dlqr(a_ed.T, C_M.T, q_e, r_e)
        assert_gain_close(h, k_ref.T)
        m_ref = p_e @ C_M.T @ np.linalg.inv(r_e + C_M @ p_e @ C_M.T)
        assert_gain_close(m, m_ref)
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


# ------------------------------------------------------------ the fast warm solve


def envelope(rig):
    """(α_P, ω_P, α_M, ω_M) ranges of the rig's envelope (as rigctl verify grids it)."""
    return ((-1.0, 1.0), (rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s),
            (rig.eps_m, 1.0), (rig.omega_m_min_rad_per_s, rig.omega_m_max_rad_per_s))  # fmt: skip


def scaled_pi(m, w):
    """The PI design's DARE (23) as SdrePiFeedback solves it (Bryson-scaled, Q = I, R = 1)."""
    s = np.array([w.dev_alpha_p, w.dev_dp_pa, w.dev_w_nm_s])
    return m.a_wd * (s[None, :] / s[:, None]), (m.b_wd * (w.dev_u_fb_v / s))[:, None]


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_stein_in_symmetric_unknowns_equals_the_kronecker_solve(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        a_c = rng.normal(size=(n, n))
        a_c *= rng.uniform(0.1, 0.99) / np.abs(np.linalg.eigvals(a_c)).max()  # stable
        c = rng.normal(size=(n, n))
        c = c + c.T
        x = _riccati.stein(a_c, c)
        kron = np.linalg.solve(np.eye(n * n) - np.kron(a_c.T, a_c.T), c.ravel()).reshape(n, n)
        np.testing.assert_allclose(x, kron, rtol=1e-10, atol=1e-12 * np.abs(kron).max())
        np.testing.assert_array_equal(x, x.T)


def test_stein_with_reciprocal_eigenvalues_is_singular():
    assert _riccati.stein(np.diag([2.0, 0.5]), np.eye(2)) is None  # 2 * 0.5 = 1


@given(st.lists(st.tuples(*(st.floats(0.0, 1.0),) * 4), min_size=2, max_size=12))
@settings(max_examples=40, deadline=None)
def test_warm_solves_over_the_envelope_equal_dlqr_and_scipy(rig, paper, walk):
    """Both designs followed by their trackers along a walk of operating points anywhere
    in the envelope (neighbours or far apart): every gain equals control.dlqr's and P
    SciPy's, at a residual within the bound. (A start from across the envelope may be
    refused and solved cold; that is counted, and the result is the same.)

    At ω_M ~ 0 the motor angle leaves Δp (f_2 = 0 in eq. 37) and is unobservable: there
    python-control's H is garbage (1e21), and the observer's is checked by A_ed - H C_m
    being stable only. H is compared in the Bryson-scaled coordinates of the solve (its
    entries span 1e-11 to 1e3 in SI units)."""
    w = paper.controller
    lo, hi = np.array(envelope(rig)).T
    fb = SdrePiFeedback(w, T_S)
    obs = SdreObserver(rig, w, T_S, np.zeros(6))
    q_e, r_e = np.diag(w.q_observer(T_S)), np.diag(w.r_observer())
    h_scale = np.sqrt(w.q_observer(T_S))[:, None] / np.sqrt(w.r_observer())[None, :]
    for u in walk:
        ap, wp, am, om = lo + (hi - lo) * np.array(u)
        m = design_model(ap, am, wp, T_S, rig)
        k_ref, _, _ = control.dlqr(m.a_wd, m.b_wd[:, None], np.diag(w.q_feedback()), w.r_feedback())
        np.testing.assert_allclose(fb.gain(m), k_ref[0], rtol=1e-7)
        a, b = scaled_pi(m, w)
        sol = fb.riccati.solve(a, b)
        np.testing.assert_allclose(sol.p, solve_discrete_are(a, b, np.eye(3), np.eye(1)), rtol=1e-8)
        assert sol.residual <= RESIDUAL_BOUND

        a_ed, _ = observer_model(np.array([ap, am, 0.0, om, 0.0, 0.0]), wp, T_S, rig)
        h, _ = obs.gains(a_ed)
        assert np.abs(np.linalg.eigvals(a_ed - h @ C_M)).max() < 1.0
        if om >= 1.0:
            k_ref, _, _ = control.dlqr(a_ed.T, C_M.T, q_e, r_e)
            # in the scaled coordinates of the solve, where the entries are comparable
            np.testing.assert_allclose(h / h_scale, k_ref.T / h_scale, rtol=1e-6, atol=1e-9)


def test_tracker_takes_one_newton_step_along_a_smooth_sweep(rig, paper):
    """The secant prediction: along a sweep of α_P, α_M and ω_P at the pace of the paper
    scenario's references, one Hewer step per solve once the Jacobian is learnt (from the
    last solution alone it takes two); and the radius within which the last P shows the
    next one definite is below its smallest eigenvalue."""
    w = paper.controller
    fb = SdrePiFeedback(w, T_S)
    steps = []
    for t in np.arange(0.0, 0.8, 0.1 * T_S):
        m = design_model(0.5 * np.sin(t), 0.6 + 0.3 * np.cos(0.7 * t), 150 + 30 * np.sin(0.5 * t),
                         T_S, rig)  # fmt: skip
        steps.append(fb.riccati.solve(*scaled_pi(m, w)).iterations)
        # the premise of the tracker's definiteness shortcut: λ_min(P) >= ρ
        p_last, rho = fb.riccati.definite_near
        assert 0.0 < rho <= np.linalg.eigvalsh(p_last)[0]
    assert set(steps[5:]) == {1}
    assert fb.riccati.cold_solves == 0


def test_start_at_the_anti_stabilising_solution_is_refused():
    """Newton from the gain of the DARE's other solution (p = 2 - sqrt 5 < 0 for a = 2, b =
    q = r = 1) converges to it, residual ~0: P > 0 fails, and the doubling gives the
    stabilising p = 2 + sqrt 5."""
    a, b, one = np.array([[2.0]]), np.array([[1.0]]), np.eye(1)
    p_other = 2.0 - np.sqrt(5.0)
    # a definite neighbour too far to vouch for it: Cholesky decides, and refuses
    for near in (None, (np.array([[1.0]]), 0.5)):
        sol = solve_dare(a, b, one, one, np.array([[p_other]]), definite_near=near)
        assert not sol.warm
        np.testing.assert_allclose(sol.p, [[2.0 + np.sqrt(5.0)]], rtol=1e-12)
        assert abs(2.0 - sol.k[0, 0]) < 1.0


def refused_tracker(paper, rig):
    fb = SdrePiFeedback(paper.controller, T_S)
    first = scaled_pi(design_model(0.1, 0.8, 150.0, T_S, rig), paper.controller)
    fb.riccati.solve(*first)  # cold, not counted
    return fb, scaled_pi(design_model(0.11, 0.8, 150.0, T_S, rig), paper.controller)


def bad_start(tracker, k0):
    """The tracker's next start made ``k0`` (as a corrupted secant would): its last gain
    replaced, its secant being empty (after a cold solve, as here) the prediction is it."""
    _, p, _ = tracker.last
    assert not tracker.trackers.secant(0).any()
    tracker.trackers.restart(0, p, k0, 0.0)
    np.testing.assert_array_equal(tracker.predict(tracker.last[0]), k0)


def test_tracker_counts_a_warm_start_leading_to_a_non_stabilising_solution(rig, paper):
    fb, (a, b) = refused_tracker(paper, rig)
    bad_start(fb.riccati, np.zeros((1, 3)))  # A_c = A: |λ| = 1, singular Stein
    sol = fb.riccati.solve(a, b)
    assert not sol.warm and fb.riccati.cold_solves == 1
    np.testing.assert_allclose(sol.p, solve_discrete_are(a, b, np.eye(3), np.eye(1)), rtol=1e-8)
    assert residual(a, b, np.eye(3), np.eye(1), sol.p) <= RESIDUAL_BOUND


def test_tracker_counts_a_warm_solve_whose_residual_is_above_the_bound(rig, paper, monkeypatch):
    """A warm solve that cannot meet its bound (the kernel's acceptance bound made 1e-300,
    below any residual in floating point): every warm solution is refused, the doubling
    (checked against RESIDUAL_BOUND) solves it, counted, tick after tick; with the real
    bound the next warm start is accepted."""
    fb, (a, b) = refused_tracker(paper, rig)
    w = paper.controller
    strict = _riccati.Trackers(np.eye(3), np.eye(1), 1, 1e-300, w.dare_max_iter, 1e-300, 1.0)
    strict.track_one(a, b, w.dare_tol, RESIDUAL_BOUND)  # its first solve: no start, cold
    monkeypatch.setattr(fb.riccati, "_warm", strict)
    for _ in range(2):
        sol = fb.riccati.solve(a, b)
        assert not sol.warm and sol.residual <= RESIDUAL_BOUND
        assert residual(a, b, np.eye(3), np.eye(1), sol.p) <= RESIDUAL_BOUND
    assert fb.riccati.cold_solves == 2
    monkeypatch.undo()
    assert fb.riccati.solve(a, b).warm and fb.riccati.cold_solves == 0


def test_controller_exposes_its_cold_solves(paper):
    from rigctl.control.tick import scenario_controller

    ctrl = scenario_controller(paper)
    ctrl.step(0.0, 0.0, 150.0, 0.0, 0.9)
    assert ctrl.cold_solves == 0
    # both starts made useless: the observer's, which its compiled tick predicts in C, and
    # the design's (gains zero: A_c = A, whose |λ| = 1 leave the Stein equation singular)
    bad_start(ctrl.observer.riccati, np.zeros((2, 6)))
    bad_start(ctrl.feedback.riccati, np.zeros((1, 3)))
    ctrl.step(0.0, 0.0, 150.0, 0.0, 0.9)
    assert ctrl.observer.riccati.cold_solves == 1 and ctrl.feedback.riccati.cold_solves == 1
    assert ctrl.cold_solves == 2
