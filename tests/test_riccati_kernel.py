"""The compiled warm Riccati solve (rigctl/control/_riccati.pyx) on problems the laws never
posed: random stabilisable pairs of every size it takes, against SciPy; its inputs of any
strides; inputs it must refuse; and its tracker state through pickling."""

import copy
import pickle

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are

from rigctl.control import _riccati
from rigctl.control.dare import RESIDUAL_BOUND, DareError, DareTracker, residual, solve_dare


def random_problem(seed: int, n: int, m: int):
    """A random (A, B) with A's spectral radius in [0.3, 1.6] (unstable ones included)
    and random SPD Q, R."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    a *= rng.uniform(0.3, 1.6) / np.abs(np.linalg.eigvals(a)).max()
    b = rng.normal(size=(n, m))
    lq, lr = rng.normal(size=(n, n)), rng.normal(size=(m, m))
    return a, b, lq @ lq.T + 0.1 * np.eye(n), lr @ lr.T + 0.1 * np.eye(m)


def well_posed(a, b, q, r):
    """SciPy's P, for problems well enough conditioned (cond P <= 1e5) that it is a
    reference and that every solver meets the bound: SciPy's own residual passes 1e-9 at
    cond 7e8 (2e-7), the doubling's came to 8e-10 at cond 5.5e5."""
    p_ref = solve_discrete_are(a, b, q, r)
    assume(np.linalg.cond(p_ref) <= 1e5)
    return p_ref


def assert_is_scipys(p, p_ref, a, b, q, r):
    """P is the stabilising solution SciPy found, as closely as the two residuals allow:
    a relative error within cond(P) times the backward errors (SciPy's is often the larger:
    2.8e-10 against 2.9e-12 at cond 5.6e5), and its own residual within the bound."""
    mine, theirs = residual(a, b, q, r, p), residual(a, b, q, r, p_ref)
    assert mine <= RESIDUAL_BOUND
    bound = 1e-10 + 10.0 * np.linalg.cond(p_ref) * (mine + theirs)
    assert np.abs(p - p_ref).max() <= bound * np.abs(p_ref).max()
    assert np.linalg.eigvalsh(0.5 * (p + p.T))[0] > 0.0


@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 2), st.floats(0.0, 1e-5))
@settings(max_examples=200, deadline=None)
def test_warm_newton_from_a_nearby_gain_gives_scipys_solution(seed, n, m, offset):
    """A start within 1e-5 of the solution's gain (the tracker's predictions are within
    2e-5 at most) is inside Newton's quadratic convergence: warm, SciPy's P."""
    a, b, q, r = random_problem(seed, n, m)
    p_ref = well_posed(a, b, q, r)
    k_ref = np.linalg.solve(r + b.T @ p_ref @ b, b.T @ p_ref @ a)
    k0 = k_ref * (1.0 + offset * np.random.default_rng(seed).normal(size=k_ref.shape))
    if np.abs(np.linalg.eigvals(a - b @ k0)).max() >= 1.0:
        return  # a start that does not stabilise is the doubling's (tested below)
    got = _riccati.newton(a, b, q, r, k0, 1e-12, 60, RESIDUAL_BOUND, None, 0.0)
    assert got is not None
    p, k, g, steps, rel = got
    assert 1 <= steps <= 60
    assert_is_scipys(p, p_ref, a, b, q, r)
    np.testing.assert_allclose(k, np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a), rtol=1e-9,
                               atol=1e-12 * np.abs(k).max())  # fmt: skip
    np.testing.assert_allclose(g @ a, k, rtol=1e-12, atol=1e-14 * np.abs(k).max())
    assert rel <= RESIDUAL_BOUND
    assert abs(rel - residual(a, b, q, r, p)) <= 1e-12 + 0.05 * rel  # two roundings of one E


@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 2))
@settings(max_examples=100, deadline=None)
def test_any_start_gives_the_stabilising_solution_or_the_doubling_does(seed, n, m):
    """From a start anywhere (zero, or far off), solve_dare returns the stabilising P:
    warm if Newton got there, else cold; never an anti-stabilising one."""
    a, b, q, r = random_problem(seed, n, m)
    p_ref = well_posed(a, b, q, r)
    rng = np.random.default_rng(seed + 1)
    for k0 in (np.zeros((m, n)), 10.0 * rng.normal(size=(m, n))):
        sol = solve_dare(a, b, q, r, k0=k0)
        assert_is_scipys(sol.p, p_ref, a, b, q, r)
        assert np.abs(np.linalg.eigvals(a - b @ sol.k)).max() < 1.0


@given(st.integers(0, 2**32 - 1), st.integers(1, 6))
@settings(max_examples=200, deadline=None)
def test_definite_is_choleskys_verdict(seed, n):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, n))
    p = x @ x.T + rng.uniform(-1.0, 1.0) * np.eye(n)  # definite or not, near the edge
    try:
        np.linalg.cholesky(p)
        expected = True
    except np.linalg.LinAlgError:
        expected = False
    assert _riccati.definite(p) is expected


def test_strided_inputs_give_the_bits_of_contiguous_ones():
    a, b, q, r = random_problem(7, 6, 2)
    p_ref = solve_discrete_are(a, b, q, r)
    k0 = np.linalg.solve(r + b.T @ p_ref @ b, b.T @ p_ref @ a) * 1.001
    contiguous = _riccati.newton(a, b, q, r, k0, 1e-12, 60, RESIDUAL_BOUND, None, 0.0)
    strided = _riccati.newton(np.asfortranarray(a), np.asfortranarray(b), q.T.copy().T,
                              r, np.asfortranarray(k0), 1e-12, 60, RESIDUAL_BOUND, None, 0.0)  # fmt: skip
    for x, y in zip(contiguous, strided, strict=True):
        assert np.array_equal(x, y)
    # a tracker's solve of the same, its start that K_0 and B broadcast (stride 0)
    tracker = _riccati.Trackers(q, r, 1, 1e-12, 60, RESIDUAL_BOUND, 0.1)
    tracker.track_one(a, b, 1e-12, RESIDUAL_BOUND)
    tracker.restart(0, p_ref, k0, 1e-12)
    status, p, k, *_ = tracker.track_one(np.asfortranarray(a), np.broadcast_to(b, (6, 2)),
                                         1e-12, RESIDUAL_BOUND)  # fmt: skip
    assert status == _riccati.STATUS["warm"]
    assert np.array_equal(p, contiguous[0]) and np.array_equal(k, contiguous[1])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((np.eye(7), np.ones((7, 1)), np.eye(7), np.eye(1)), "n = 7, m = 1: needs n <= 6"),
        ((np.eye(3), np.ones((3, 3)), np.eye(3), np.eye(3)), "n = 3, m = 3: needs n <= 6, m <= 2"),
        ((np.eye(3), np.ones((3, 1)), np.eye(2), np.eye(1)), "Q has shape (2, 2), needs (3, 3)"),
        ((np.eye(3, dtype=np.float32), np.ones((3, 1)), np.eye(3), np.eye(1)),
         "A must be a 2-d float64 array, not 2-d float32"),
        ((np.eye(3), np.ones((3, 1)), np.eye(3), np.eye(1).ravel()),
         "R must be a 2-d float64 array, not 1-d float64"),
    ],
)  # fmt: skip
def test_the_kernel_refuses_what_it_cannot_take_naming_it(args, message):
    a, b, q, r = args
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        _riccati.newton(a, b, q, r, np.zeros((b.shape[1], a.shape[0])), 1e-12, 60,
                        RESIDUAL_BOUND, None, 0.0)  # fmt: skip


def test_a_tracker_pickled_mid_run_goes_on_with_the_same_bits():
    """A campaign's tasks and copy.deepcopy carry a tracker with its secant, its last
    solution and its count: the copy's next solves equal the original's."""
    a, b, q, r = random_problem(3, 3, 1)
    tracker = DareTracker(q, r, tol=1e-12, max_iter=60)
    walk = [a * (1.0 + 1e-3 * np.sin(t)) for t in range(12)]
    for a_t in walk[:6]:
        tracker.solve(a_t, b)
    copies = [pickle.loads(pickle.dumps(tracker)), copy.deepcopy(tracker)]
    for a_t in walk[6:]:
        want = tracker.solve(a_t, b)
        assert want.warm
        for c in copies:
            got = c.solve(a_t, b)
            assert np.array_equal(got.p, want.p) and np.array_equal(got.k, want.k)
            assert got.iterations == want.iterations and got.residual == want.residual
    assert [c.cold_solves for c in copies] == [tracker.cold_solves] * 2


@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 2))
@settings(max_examples=200, deadline=None)
def test_the_cold_doubling_gives_scipys_solution(seed, n, m):
    a, b, q, r = random_problem(seed, n, m)
    p_ref = well_posed(a, b, q, r)
    sol = solve_dare(a, b, q, r)  # no start: the doubling
    assert not sol.warm and sol.iterations >= 1
    assert_is_scipys(sol.p, p_ref, a, b, q, r)
    assert sol.residual <= RESIDUAL_BOUND
    assert abs(sol.residual - residual(a, b, q, r, sol.p)) <= 1e-12 + 0.05 * sol.residual


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_data_raise_dare_error_not_a_crash(bad):
    a, b, q, r = random_problem(5, 3, 1)
    a[1, 2] = bad
    with pytest.raises(DareError, match="doubling"):
        solve_dare(a, b, q, r)
    with pytest.raises(DareError):
        solve_dare(a, b, q, r, k0=np.zeros((1, 3)))  # warm refused, then cold


def test_a_tracker_refuses_what_it_cannot_take_before_it_moves():
    """A float32 B, a matrix of the wrong shape, None: ValueError or TypeError naming it,
    and the tracker's state as before (its next solve equals an untouched copy's)."""
    a, b, q, r = random_problem(9, 3, 1)
    tracker = _riccati.Trackers(q, r, 1, 1e-12, 60, RESIDUAL_BOUND, 0.1)
    tracker.track_one(a, b, 1e-12, RESIDUAL_BOUND)
    untouched = copy.deepcopy(tracker)
    moved = a * 1.001
    with pytest.raises(ValueError, match="B must be a 2-d float64 array, not 2-d float32"):
        tracker.track_one(moved, b.astype(np.float32), 1e-12, RESIDUAL_BOUND)
    with pytest.raises(ValueError, match=r"A has shape \(2, 2\), needs \(3, 3\)"):
        tracker.track_one(moved[:2, :2], b, 1e-12, RESIDUAL_BOUND)
    with pytest.raises(TypeError):
        tracker.track_one(None, b, 1e-12, RESIDUAL_BOUND)
    with pytest.raises(TypeError):
        _riccati.newton(a, b, q, r, None, 1e-12, 60, RESIDUAL_BOUND, None, 0.0)
    with pytest.raises(ValueError, match="track_one on 2 members"):
        _riccati.Trackers(q, r, 2, 1e-12, 60, RESIDUAL_BOUND, 0.1).track_one(a, b, 1e-12, 1e-9)
    want = untouched.track_one(moved, b, 1e-12, RESIDUAL_BOUND)
    got = tracker.track_one(moved, b, 1e-12, RESIDUAL_BOUND)
    for x, y in zip(got, want, strict=True):
        assert np.array_equal(x, y)
    assert np.array_equal(tracker.cold_solves, untouched.cold_solves)


def test_solve_dare_beyond_the_kernels_sizes_is_a_value_error_naming_them():
    a, b = np.eye(7) * 0.5, np.ones((7, 1))
    with pytest.raises(ValueError, match="n = 7, m = 1: needs n <= 6, m <= 2"):
        solve_dare(a, b, np.eye(7), np.eye(1))
