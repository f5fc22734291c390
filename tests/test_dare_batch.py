"""The Riccati trackers the compiled ticks solve with: on the equations closed-loop runs
on several plants actually posed, every solve is DareTracker.solve's to the last bit; in
a batch (rigctl.control.dare.BatchDareTracker, the campaign's), a refused warm start is
solved cold for its member alone, and a member whose A did not move learns nothing."""

import dataclasses

import numpy as np
import pytest

import rigctl.sim
from rigctl.analysis.compute_bench import watch_riccati
from rigctl.campaign import drawn_scenario, draws, load_uncertainty
from rigctl.control import _feedback
from rigctl.control.dare import BatchDareTracker, DareTracker, residual
from rigctl.control.sdc import ARRAYS, f_c, f_pump
from rigctl.control.sdre_pi import SdrePiFeedback, feedback_kernel
from rigctl.sim import simulate

MEMBERS = 6
SECONDS = 80.0  # the whole paper scenario: 1600 equations of each kind
T_S = 0.05


@pytest.fixture(scope="module")
def recorded(paper):
    """Per member (a draw of the campaign's box) and per tracker kind, the (A, B) of every
    tick of a real closed-loop run (compute_bench.watch_riccati), what the run's tracker
    kept after it ((A, P, K)) and its cold solves so far."""
    sc = dataclasses.replace(paper, duration_s=SECONDS)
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
        runs.append(log)
    return runs


@pytest.mark.parametrize(("n", "m"), [(3, 1), (6, 2)])
def test_every_compiled_solve_is_dare_trackers_to_the_last_bit(recorded, paper, n, m):
    """The design's and the observer's ticks solve in C per member; a DareTracker given the
    same equations keeps the same A, P, K and cold solves, every residual its own."""
    w = paper.controller
    for run in recorded:
        again = DareTracker(np.eye(n), np.eye(m), tol=w.dare_tol, max_iter=w.dare_max_iter)
        assert len(run[n]) == SECONDS / T_S
        for k, (a, b, (a_run, p_run, k_run), cold) in enumerate(run[n]):
            sol = again.solve(a, b)
            assert np.array_equal(a_run, a) and again.cold_solves == cold, k
            assert np.array_equal(sol.p, p_run) and np.array_equal(sol.k, k_run), k
            assert abs(sol.residual - residual(a, b, again.q, again.r, sol.p)) <= 1e-13


def design_batch(paper, members):
    """The design ticks of ``members`` solved members of the paper's model, in one batch,
    with their BatchDareTracker."""
    w = paper.controller
    riccati = BatchDareTracker(np.eye(3), np.eye(1), members, tol=w.dare_tol,
                               max_iter=w.dare_max_iter)  # fmt: skip
    return riccati, feedback_kernel(w, T_S, riccati, np.arange(members), np.zeros((members, 3)))


def coefficients(paper, alpha_p, alpha_m, omega_p):
    rig = paper.model
    return f_pump(alpha_p, omega_p, rig, ARRAYS), f_c(alpha_m, rig, ARRAYS)


def test_a_refused_warm_start_is_solved_cold_for_that_member_alone(paper):
    """Member 0's start made useless (its gain zero: A_c = A, singular): it alone is solved
    cold and counted; the others stay warm and equal their own feedbacks."""
    riccati, batch = design_batch(paper, MEMBERS)
    params = _feedback.pack(paper.model)
    alone = [SdrePiFeedback(paper.controller, T_S) for _ in range(MEMBERS)]
    alpha_p = np.linspace(-0.4, 0.4, MEMBERS)
    for step, alpha_m in enumerate((0.8, 0.81)):
        if step:
            _, p, _ = riccati.trackers.last(0)
            riccati.trackers.restart(0, p, np.zeros((1, 3)), 0.0)  # its secant empty: cold before
        f, fc = coefficients(paper, alpha_p, np.full(MEMBERS, alpha_m), 150.0)
        k_w = batch.tick(f, fc, params, np.ones(MEMBERS, dtype=bool))[0]
    assert riccati.cold_solves.tolist() == [1] + [0] * (MEMBERS - 1)
    for i, fb in enumerate(alone):
        for alpha_m in (0.8, 0.81):
            f, fc = coefficients(paper, alpha_p[i], alpha_m, 150.0)
            want = fb.kernel.tick_one(float(f), float(fc), params, True)[0]
        if i == 0:
            np.testing.assert_allclose(k_w[0], want, rtol=1e-9)  # cold, not warm: the same P
        else:
            np.testing.assert_array_equal(k_w[i], want)


def test_a_member_whose_a_did_not_move_learns_nothing(paper):
    """A member whose A is last tick's (ΔA = 0, as at rest before the first command) makes
    no secant update, as its own tracker; the members whose A moved learn."""
    riccati, batch = design_batch(paper, MEMBERS)
    params = _feedback.pack(paper.model)
    alpha_p = np.linspace(-0.4, 0.4, MEMBERS)
    for alpha_m in (0.8, 0.81, 0.82):
        am = np.full(MEMBERS, alpha_m)
        am[0] = 0.8  # member 0 stays
        batch.tick(*coefficients(paper, alpha_p, am, 150.0), params, np.ones(MEMBERS, bool))
    assert not riccati.trackers.secant(0).any()
    assert all(riccati.trackers.secant(i).any() for i in range(1, MEMBERS))
    assert not riccati.cold_solves.any()
