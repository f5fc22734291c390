"""The PI design's compiled tick (rigctl/control/_feedback.pyx): the gain, the compensation
coefficients and A_wd - b_wd k_w' as the design model's parts give them, a batch member
(solved or fixed, compensated or not) its own controller's to the bit, its trackers kept
through pickling, a failed Riccati solve raised by name, and bad input refused by name."""

import copy
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigctl.control import _feedback
from rigctl.control.batch import stack
from rigctl.control.dare import BatchDareTracker, DareError, DareTracker
from rigctl.control.lqr_pi import FixedGainFeedback
from rigctl.control.sdc import ARRAYS, f_c, f_pump
from rigctl.control.sdre_pi import SdrePiFeedback, design_model, feedback_kernel

from .test_plant_kernel import drawn_plants

T_S = 0.05


def points(rig, n):
    """n ticks' (α̂_P, α̂_M, ω_P) over the envelope."""
    return st.lists(
        st.tuples(
            st.floats(-0.95, 0.95),
            st.floats(rig.eps_m, 1.0),
            st.floats(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s),
        ),
        min_size=n,
        max_size=n,
    )


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_a_tick_is_the_design_models_gain_compensation_and_closed_loop(paper, data):
    """tick_one gives what the design model (15)-(21), the gain (24) of an equal tracker,
    the coefficients (30)-(31) (numpy's, within rounding) and A_wd - b_wd k_w' give."""
    rig, w = paper.model, paper.controller
    fb, ref = SdrePiFeedback(w, T_S), SdrePiFeedback(w, T_S)
    params = _feedback.pack(rig)
    compensated = data.draw(st.booleans())
    for alpha_p, alpha_m, omega_p in data.draw(points(rig, 5)):
        f, fc = f_pump(alpha_p, omega_p, rig), f_c(alpha_m, rig)
        k_w, k_v1, k_v0, a_cl = fb.kernel.tick_one(f, fc, params, compensated)
        m = design_model(alpha_p, alpha_m, omega_p, T_S, rig)
        k_ref = ref.gain(m)
        np.testing.assert_array_equal(k_w, k_ref)
        if compensated:  # eq. (30)-(31) as rigctl.control.disturbance derives them, in numpy
            a_c = m.a_d - np.outer(m.b_d, k_ref[:2])
            s = m.c @ (a_c - np.trace(a_c) * np.eye(2))
            want = np.array([-(m.c @ m.e_d), -(s @ m.e_d)]) / (s @ m.b_d)
            np.testing.assert_allclose([k_v1, k_v0], want, rtol=1e-9)
        else:
            assert (k_v1, k_v0) == (0.0, 0.0)
        np.testing.assert_array_equal(a_cl, m.a_wd - m.b_wd[:, None] * k_ref)
        assert fb.riccati.last[2].tolist() == ref.riccati.last[2].tolist()


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_a_batch_member_is_its_own_feedback_to_the_bit(paper, data):
    """B members of drawn plants, each solved or fixed and compensated or not, ticked
    together, give member by member what each one's own kernel gives alone."""
    w = paper.controller
    n = data.draw(st.integers(1, 5))
    plants = drawn_plants(paper.model, data.draw(st.lists(st.integers(0, 2**32 - 1),
                                                           min_size=n, max_size=n)))  # fmt: skip
    fixed = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    compensated = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    alone = [FixedGainFeedback(p, w, T_S) if f else SdrePiFeedback(w, T_S)
             for p, f in zip(plants, fixed, strict=True)]  # fmt: skip
    gains = np.array([fb.k_w if f else np.zeros(3) for fb, f in zip(alone, fixed, strict=True)])
    solved = np.where(fixed, -1, np.cumsum(~fixed) - 1)
    riccati = BatchDareTracker(np.eye(3), np.eye(1), int((~fixed).sum()), tol=w.dare_tol,
                               max_iter=w.dare_max_iter)  # fmt: skip
    batch = feedback_kernel(w, T_S, riccati if (~fixed).any() else None, solved, gains)
    model = stack(plants)
    for alpha_p, alpha_m, omega_p in data.draw(points(paper.model, 4)):
        ap = alpha_p * np.linspace(1.0, 0.5, n)  # each member its own estimate
        f, fc = f_pump(ap, omega_p, model, ARRAYS), f_c(alpha_m, model, ARRAYS)
        k_w, k_v1, k_v0, a_cl = batch.tick(f, fc, _feedback.pack(model), compensated)
        for i, (fb, p) in enumerate(zip(alone, plants, strict=True)):
            one = fb.kernel.tick_one(f_pump(ap[i], omega_p, p), f_c(alpha_m, p),
                                     _feedback.pack(p), bool(compensated[i]))  # fmt: skip
            np.testing.assert_array_equal(k_w[i], one[0])
            assert (k_v1[i], k_v0[i]) == one[1:3]
            np.testing.assert_array_equal(a_cl[i], one[3])


def test_the_batchs_design_model_is_each_members(paper):
    plants = drawn_plants(paper.model, range(4))
    rng = np.random.default_rng(1)
    ap, am = rng.uniform(-0.9, 0.9, 4), rng.uniform(0.2, 1.0, 4)
    m = design_model(ap, am, 150.0, T_S, stack(plants), ARRAYS)
    assert m.a_wd.shape == (4, 3, 3) and m.b_wd.shape == (4, 3) and m.c.shape == (4, 2)
    for i, p in enumerate(plants):
        for got, want in zip(m, design_model(ap[i], am[i], 150.0, T_S, p), strict=True):
            np.testing.assert_array_equal(got[i], want)


def test_a_fixed_gain_is_its_own_and_solves_nothing(paper):
    fb = FixedGainFeedback(paper.model, paper.controller, T_S)
    params = _feedback.pack(paper.model)
    k_w, k_v1, k_v0, a_cl = fb.kernel.tick_one(1e-3, 2e-6, params, False)
    np.testing.assert_array_equal(k_w, fb.k_w)
    assert (k_v1, k_v0) == (0.0, 0.0) and fb.riccati.last is None
    a_wd, b_wd, _, _ = _feedback.design(1e-3, 2e-6, T_S, params)
    np.testing.assert_array_equal(a_cl, a_wd - b_wd[:, None] * fb.k_w)
    np.testing.assert_array_equal(fb.gain(design_model(0.2, 0.5, 100.0, T_S, paper.model)),
                                  fb.k_w)  # fmt: skip


def test_a_copy_continues_as_the_original(paper):
    """Pickled or deep-copied mid-run, the feedback's kernel and tracker go on with the
    original's bits, the copy's kernel solving with the copy's own tracker."""
    fb = SdrePiFeedback(paper.controller, T_S)
    params = _feedback.pack(paper.model)
    for k in range(4):
        fb.kernel.tick_one(1e-3 * (1 + k), 2e-6, params, True)
    copies = [pickle.loads(pickle.dumps(fb)), copy.deepcopy(fb)]
    for k in range(4):
        want = fb.kernel.tick_one(1.5e-3 + 1e-5 * k, 2.1e-6, params, True)
        for other in copies:
            got = other.kernel.tick_one(1.5e-3 + 1e-5 * k, 2.1e-6, params, True)
            np.testing.assert_array_equal(got[0], want[0])
            assert got[1:3] == want[1:3]
    for other in copies:
        assert other.kernel.trackers is other.riccati.trackers
        assert other.riccati.trackers is not fb.riccati.trackers


def test_a_failed_riccati_solve_is_raised_by_name(paper):
    fb = SdrePiFeedback(paper.controller, T_S)
    params = _feedback.pack(paper.model)
    fb.kernel.tick_one(1e-3, 2e-6, params, True)
    with pytest.raises(DareError, match="doubling"):
        fb.kernel.tick_one(math.nan, 2e-6, params, True)
    assert fb.riccati.cold_solves == 1


def test_bad_input_is_refused_by_name(paper):
    w = paper.controller
    params = _feedback.pack(paper.model)
    assert params.shape == (1, len(_feedback.FIELDS))
    pi = DareTracker(np.eye(3), np.eye(1), tol=w.dare_tol, max_iter=w.dare_max_iter)
    with pytest.raises(ValueError, match="solved members need their trackers"):
        feedback_kernel(w, T_S, None, [0], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="not of the solved members' 3-state, 1-input"):
        feedback_kernel(w, T_S, DareTracker(np.eye(6), np.eye(2), tol=1e-12, max_iter=20), [0],
                        np.zeros((1, 3)))  # fmt: skip
    with pytest.raises(ValueError, match="not of the solved members' 3-state, 1-input"):
        feedback_kernel(w, T_S, pi, [1], np.zeros((1, 3)))  # member 1 of a tracker of one
    with pytest.raises(ValueError, match=r"fixed has shape \(1, 2\)"):
        feedback_kernel(w, T_S, pi, [0], np.zeros((1, 2)))
    two = feedback_kernel(w, T_S, None, [-1, -1], np.zeros((2, 3)))
    for call in (lambda: two.tick_one(1e-3, 2e-6, params, True),
                 lambda: two.gain(np.eye(3), np.zeros(3))):  # fmt: skip
        with pytest.raises(ValueError, match="on 2 members"):
            call()
    with pytest.raises(ValueError, match="3 parameter sets for 2 members"):
        two.tick(1e-3, 2e-6, np.tile(params, (3, 1)), True)
    with pytest.raises(ValueError, match=r"params has shape \(1, 2\)"):
        two.tick(1e-3, 2e-6, params[:, :2], True)
    with pytest.raises(ValueError, match="different lengths"):
        _feedback.design(np.ones(2), np.ones(3), T_S, params)
