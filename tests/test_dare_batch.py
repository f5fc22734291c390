"""The batch of Riccati trackers (rigctl.control.dare.BatchDareTracker) against one
DareTracker per member: the equations a closed-loop run on each of several plants
actually posed, every member's P, K and M equal to the last bit, tick by tick."""

import dataclasses
import warnings

import numpy as np
import pytest

import rigctl.sim
from rigctl.analysis.compute_bench import watch_riccati
from rigctl.campaign import drawn_scenario, draws, load_uncertainty
from rigctl.control.dare import BatchDareTracker, DareTracker, residual
from rigctl.sim import simulate

MEMBERS = 6
SECONDS = 80.0  # the whole paper scenario: 1600 equations of each kind


@pytest.fixture(scope="module")
def recorded(paper):
    """Per member (a draw of the campaign's box) and per tracker kind, the (A, B) of every
    tick of a real closed-loop run (compute_bench.watch_riccati) and the scalar tracker's
    solution: solved again by a DareTracker of its own, whose solutions, residuals and
    cold solves must be what the run's compiled ticks kept, to the bit."""
    sc = dataclasses.replace(paper, duration_s=SECONDS)
    w = paper.controller
    runs = []
    real = rigctl.sim.scenario_controller
    for draw in draws(load_uncertainty(), MEMBERS, seed=11):
        log: dict[int, list] = {3: [], 6: []}

        def after(kind, tracker, a, b, log=log):
            log[a.shape[0]].append((a, b, tracker.last, tracker.cold_solves))

        def watched(sc, *args, after=after):
            ctrl = real(sc, *args)
            watch_riccati(ctrl, lambda *_: None, after)
            return ctrl

        rigctl.sim.scenario_controller = watched
        try:
            simulate(drawn_scenario(sc, draw, "full"))
        finally:
            rigctl.sim.scenario_controller = real
        for n, m in ((3, 1), (6, 2)):
            again = DareTracker(np.eye(n), np.eye(m), tol=w.dare_tol, max_iter=w.dare_max_iter)
            solved = []
            for k, (a, b, (a_run, p_run, k_run), cold) in enumerate(log[n]):
                sol = again.solve(a, b)
                assert np.array_equal(a_run, a) and again.cold_solves == cold, (n, k)
                assert np.array_equal(sol.p, p_run) and np.array_equal(sol.k, k_run), (n, k)
                assert abs(sol.residual - residual(a, b, again.q, again.r, sol.p)) <= 1e-13
                solved.append((a, b, sol, cold))
            log[n] = solved
        runs.append(log)
    return runs


@pytest.mark.parametrize("n", [3, 6])
def test_batch_equals_each_members_own_tracker_to_the_last_bit(recorded, paper, n):
    ticks = len(recorded[0][n])
    w = paper.controller
    m = 1 if n == 3 else 2
    batch = BatchDareTracker(np.eye(n), np.eye(m), MEMBERS, tol=w.dare_tol,
                             max_iter=w.dare_max_iter)  # fmt: skip
    for k in range(ticks):
        a = np.stack([run[n][k][0] for run in recorded])
        b = np.stack([run[n][k][1] for run in recorded])
        out = batch.solve(a, b)
        for i, run in enumerate(recorded):
            sol, cold = run[n][k][2], run[n][k][3]
            assert np.array_equal(out.p[i], sol.p), (k, i)
            assert np.array_equal(out.k[i], sol.k), (k, i)
            assert np.array_equal(out.m[i], sol.m), (k, i)
            assert out.residual[i] == sol.residual, (k, i)
            assert batch.cold_solves[i] == cold, (k, i)


def test_a_refused_warm_start_is_solved_cold_for_that_member_alone(paper, recorded):
    """Member 0's start made useless (a gain far off): it alone is solved cold and counted;
    the others stay warm and equal their trackers."""
    w = paper.controller
    batch = BatchDareTracker(np.eye(3), np.eye(1), MEMBERS, tol=w.dare_tol,
                             max_iter=w.dare_max_iter)  # fmt: skip

    def tick(k):
        return (np.stack([run[3][k][0] for run in recorded]),
                np.stack([run[3][k][1] for run in recorded]))  # fmt: skip

    batch.solve(*tick(0))
    a, b = tick(1)
    k0 = batch.predict(a)
    k0[0] *= -50.0  # an anti-stabilising start
    out = batch.solve(a, b, k0)
    assert not out.warm[0] and out.warm[1:].all()
    assert batch.cold_solves.tolist() == [1] + [0] * (MEMBERS - 1)
    np.testing.assert_allclose(out.k[0], recorded[0][3][1][2].k, rtol=1e-9)
    for i in range(1, MEMBERS):
        assert np.array_equal(out.k[i], recorded[i][3][1][2].k)


def test_a_member_whose_a_did_not_move_learns_nothing_and_warns_of_nothing(paper, recorded):
    """A member whose A is last tick's (ΔA = 0, as at rest before the first command) makes
    no secant update, as DareTracker's `elif size > 0`, and no 0/0 warning either; the
    members whose A moved learn as their own trackers do."""
    w = paper.controller
    batch = BatchDareTracker(np.eye(3), np.eye(1), MEMBERS, tol=w.dare_tol,
                             max_iter=w.dare_max_iter)  # fmt: skip
    alone = DareTracker(np.eye(3), np.eye(1), tol=w.dare_tol, max_iter=w.dare_max_iter)
    a0 = np.stack([run[3][0][0] for run in recorded])
    b = np.stack([run[3][0][1] for run in recorded])
    a1 = np.stack([run[3][1][0] for run in recorded])
    a1[0] = a0[0]
    batch.solve(a0, b)
    alone.solve(a0[0], b[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch.solve(a1, b)
    alone.solve(a1[0], b[0])
    assert not batch._warm.secant(0).any() and not alone._warm.secant(0).any()
    assert all(batch._warm.secant(i).any() for i in range(1, MEMBERS))
