"""The observer's compiled tick (rigctl/control/_observer.pyx): eq. (39) with the gains of
eq. (42) as numpy writes them, a batch member its own observer to the bit, its memory
pickled whole, a failed Riccati solve raised by name, and bad input refused by name."""

import copy
import math
import pickle
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigctl.control import _observer
from rigctl.control.batch import _Observer, stack
from rigctl.control.dare import DareError, DareTracker
from rigctl.control.observer import C_M, SdreObserver, observer_model, sdc_coefficients
from rigctl.control.sdc import ARRAYS

from .test_plant_kernel import drawn_plants

T_S = 0.05


def estimates(rig):
    """x̂ over the envelope and beyond it: the estimate is not held to the stops."""
    return st.tuples(
        st.floats(-1.2, 1.2),
        st.floats(rig.eps_m, 1.2),
        st.floats(-rig.dp_max_pa, rig.dp_max_pa),
        st.floats(-300.0, 300.0),
        st.floats(-1e-4, 1e-4),
        st.floats(-60.0, 60.0),
    )


def ticks(rig, n):
    """n ticks of measurements, pump speed and commands."""
    return st.lists(
        st.tuples(
            st.floats(-rig.dp_max_pa, rig.dp_max_pa),
            st.floats(-300.0, 300.0),
            st.floats(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s),
            st.floats(-10.0, 10.0),
            st.floats(-10.0, 10.0),
        ),
        min_size=n,
        max_size=n,
    )


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_a_tick_is_eq_39_with_the_gains_of_eq_42(paper, data):
    """The correction and prediction equal numpy's writing of them, from the same A_ed,
    B_ed and gains, within rounding (the kernel sums in its own order)."""
    rig, w = paper.model, paper.controller
    x0 = np.array(data.draw(estimates(rig)))
    obs = SdreObserver(rig, w, T_S, x0)
    ref = SdreObserver(rig, w, T_S, x0)  # its own tracker, to give the gains of the tick
    for dp, om, omega_p, u_p, u_m in data.draw(ticks(rig, 5)):
        x = obs.x_hat.copy()
        a_ed, b_ed = observer_model(x, omega_p, T_S, rig)
        h, m = ref.gains(a_ed)
        innovation = np.array([dp, om]) - C_M @ x
        c = obs.correct((dp, om), omega_p)
        scale = np.abs(x) + np.abs(m) @ np.abs(innovation) + 1e-300
        assert np.all(np.abs(c.x_hat - (x + m @ innovation)) <= 1e-12 * scale)
        np.testing.assert_array_equal(c.h, h)
        a_err = obs.predict(u_p, u_m)
        x_next = a_ed @ x + b_ed @ np.array([u_p, u_m]) + h @ innovation
        x_next[4] += rig.leak_m3_per_s_pa * (x_next[2] - x[2])
        scale = np.abs(a_ed) @ np.abs(x) + np.abs(b_ed) @ np.abs([u_p, u_m]) + 1e-300
        scale += np.abs(h) @ np.abs(innovation)
        scale[4] += rig.leak_m3_per_s_pa * (np.abs(x_next[2]) + np.abs(x[2]))
        assert np.all(np.abs(obs.x_hat - x_next) <= 1e-12 * scale)
        np.testing.assert_array_equal(a_err, a_ed - h @ C_M)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_a_batch_member_is_its_own_observer_to_the_bit(paper, data):
    """B observers of drawn plants, ticked together, give member by member the floats of
    each ticked alone: the estimates, the corrections and A_ed - H C_m."""
    w = paper.controller
    n = data.draw(st.integers(1, 5))
    seeds = data.draw(st.lists(st.integers(0, 2**32 - 1), min_size=n, max_size=n))
    plants = drawn_plants(paper.model, seeds)
    x0 = np.array([data.draw(estimates(paper.model)) for _ in range(n)])
    batch = _Observer(stack(plants), w, T_S, x0)
    alone = [SdreObserver(p, w, T_S, x) for p, x in zip(plants, x0, strict=True)]
    for dp, om, omega_p, u_p, u_m in data.draw(ticks(paper.model, 4)):
        dps = dp * np.linspace(0.5, 1.0, n)  # each member its own measurement and command
        ums = u_m * np.linspace(1.0, 0.5, n)
        corrected = batch.correct(dps, np.full(n, om), omega_p)
        a_err = batch.predict(np.full(n, u_p), ums)
        for i, obs in enumerate(alone):
            np.testing.assert_array_equal(corrected[i], obs.correct((dps[i], om), omega_p).x_hat)
            np.testing.assert_array_equal(a_err[i], obs.predict(u_p, ums[i]))
            np.testing.assert_array_equal(batch.x_hat[i], obs.x_hat)


def test_the_batchs_model_is_each_members(paper):
    plants = drawn_plants(paper.model, range(4))
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 1, 4), rng.uniform(0.2, 1, 4), rng.uniform(0, 3e7, 4),
                         rng.uniform(0, 200, 4), np.zeros(4), np.zeros(4)])  # fmt: skip
    a, b = observer_model(x, 150.0, T_S, stack(plants), ARRAYS)
    assert a.shape == (4, 6, 6) and b.shape == (4, 6, 2)
    for i, p in enumerate(plants):
        a_i, b_i = observer_model(x[i], 150.0, T_S, p)
        np.testing.assert_array_equal(a[i], a_i)
        np.testing.assert_array_equal(b[i], b_i)


def test_a_kept_estimate_stays_that_ticks(paper):
    """x_hat is a new array every prediction: the controller's x̂(k), kept in its output,
    is not overwritten by the next tick's."""
    obs = SdreObserver(paper.model, paper.controller, T_S, np.zeros(6))
    kept = obs.x_hat
    before = kept.copy()
    obs.correct((1e6, 10.0), 150.0)
    obs.predict(2.0, 5.0)
    np.testing.assert_array_equal(kept, before)
    assert not np.array_equal(obs.x_hat, before)


def test_a_copy_continues_as_the_original(paper):
    """Pickled or deep-copied mid-run (a campaign's task, rigctl.analysis.full_loop's map),
    the observer and its Riccati tracker go on with the original's bits, and the copy's
    tracker is its own."""
    obs = SdreObserver(paper.model, paper.controller, T_S, np.zeros(6))
    for k in range(5):
        obs.correct((1e6 * k, 5.0 * k), 150.0)
        obs.predict(1.0, 5.0)
    copies = [pickle.loads(pickle.dumps(obs)), copy.deepcopy(obs)]
    for k in range(5):
        c = obs.correct((2e6, 30.0 + k), 160.0)
        a = obs.predict(1.5, 5.0)
        for other in copies:
            np.testing.assert_array_equal(other.correct((2e6, 30.0 + k), 160.0).x_hat, c.x_hat)
            np.testing.assert_array_equal(other.predict(1.5, 5.0), a)
    for other in copies:
        assert other.riccati.trackers is not obs.riccati.trackers
        assert other._kernel.trackers is other.riccati.trackers


def test_a_tick_is_correct_then_predict(paper):
    """A prediction without its tick's correction (whose step it needs), or a second
    correction, is refused by name; the order then goes on."""
    obs = SdreObserver(paper.model, paper.controller, T_S, np.zeros(6))
    with pytest.raises(RuntimeError, match="predict without this tick's correct"):
        obs.predict(0.0, 5.0)
    obs.correct((0.0, 0.0), 150.0)
    with pytest.raises(RuntimeError, match="correct twice in a tick"):
        obs.correct((0.0, 0.0), 150.0)
    obs.predict(0.0, 5.0)
    with pytest.raises(RuntimeError, match="predict without this tick's correct"):
        obs.predict(0.0, 5.0)
    obs.correct((1e5, 1.0), 150.0)


def test_a_failed_riccati_solve_is_raised_by_name(paper):
    """A non-finite estimate: the warm start is refused, the doubling diverges, and the
    tick raises the doubling's DareError; the refusal is counted."""
    obs = SdreObserver(paper.model, paper.controller, T_S, np.zeros(6))
    obs.correct((0.0, 0.0), 150.0)
    obs.predict(0.0, 5.0)
    obs.x_hat = np.array([math.nan, 0.5, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(DareError, match="doubling"):
        obs.correct((0.0, 0.0), 150.0)
    assert obs.riccati.cold_solves == 1
    with pytest.raises(RuntimeError, match="predict without"):  # no step to predict with
        obs.predict(0.0, 5.0)


def test_bad_input_is_refused_by_name(paper):
    rig, w = paper.model, paper.controller
    params = _observer.pack(rig)
    assert params.shape == (1, len(_observer.FIELDS))
    one = DareTracker(np.eye(6), np.eye(2), tol=w.dare_tol, max_iter=w.dare_max_iter)
    scaling = (np.ones((6, 6)), np.zeros((6, 2)), np.ones((6, 2)))

    def kernel(params=params, trackers=one.trackers, x0=None, scaling=scaling):
        x0 = np.zeros((1, 6)) if x0 is None else x0
        return _observer.ObserverKernel(params, T_S, *scaling, trackers, 1e-12, x0)

    with pytest.raises(ValueError, match=r"x̂0 has shape \(6,\)"):
        kernel(x0=np.zeros(6))
    with pytest.raises(ValueError, match="3 parameter sets for 2 observers"):
        kernel(params=np.tile(params, (3, 1)), x0=np.zeros((2, 6)))
    with pytest.raises(ValueError, match="not of B 6-state, 2-output"):
        kernel(trackers=DareTracker(np.eye(3), np.eye(1), tol=1e-12, max_iter=20).trackers)
    with pytest.raises(ValueError, match=r"similarity has shape \(5, 5\)"):
        kernel(scaling=(np.ones((5, 5)), *scaling[1:]))
    with pytest.raises(ValueError, match=r"x̂ has shape \(1, 5\)"):
        kernel().x_hat = np.zeros((1, 5))
    ragged = SimpleNamespace(**{f: np.ones(2) for f in _observer.FIELDS})
    ragged.t_up_s = np.ones(3)
    with pytest.raises(ValueError, match="observer parameters of different lengths"):
        _observer.pack(ragged)
    two = _Observer(stack(drawn_plants(rig, range(2))), w, T_S, np.zeros((2, 6)))._kernel
    for call in (lambda: two.correct_one(0.0, 0.0, 1.0, 1.0, 1.0),
                 lambda: two.predict_one(0.0, 0.0), lambda: two.gains(np.eye(6))):  # fmt: skip
        with pytest.raises(ValueError, match="on 2 observers"):
            call()
    with pytest.raises(ValueError, match=r"A_ed has shape \(6, 5\)"):
        kernel().gains(np.eye(6)[:, :5])


def test_the_sdc_coefficients_are_the_batchs_too(paper):
    plants = drawn_plants(paper.model, range(3))
    x = np.array([[0.3, 0.7, 1e7, 80.0, 0.0, 0.0]] * 3)
    f = sdc_coefficients(x, 150.0, stack(plants), ARRAYS)
    for i, p in enumerate(plants):
        assert tuple(v[i] for v in f) == sdc_coefficients(x[i], 150.0, p)
