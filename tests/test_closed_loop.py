"""The whole loop of Fig. 6 against the nonlinear plant, on the shipped scenarios."""

import dataclasses

import numpy as np
import pytest

import rigctl.sim
from rigctl.analysis.compute_bench import watch_riccati
from rigctl.control.dare import residual
from rigctl.control.tick import scenario_controller
from rigctl.params import load_scenario
from rigctl.sim import report, report_text, simulate

from .conftest import SCENARIOS


@pytest.fixture(scope="module")
def paper_run(paper):
    return simulate(paper)


def torque_error_bound_nm(sc) -> float:
    """What the sampled loop cannot avoid: a measurement acts on the command one tick later
    and the command on the swashplate through its lag, so the torque trails its reference
    by about two sampling periods of its steepest slope; on top, the torque-equivalent of
    3σ Δp sensor noise at full bent-axis angle."""
    t = np.arange(0.0, sc.duration_s, 0.005)
    slope = np.abs(np.gradient([sc.tau_m_ref_nm(x) for x in t], t)).max()
    noise = 3 * sc.plant.dp_noise_pa * sc.model.v_m_m3_per_rad * np.sin(sc.model.alpha_m_max_rad)
    return 2 * sc.t_s_s * slope + noise


def test_paper_scenario_tracks_torque(paper, paper_run):
    """The paper's references are followable: the generator passes them as given."""
    rep = report(paper_run)
    np.testing.assert_array_equal(
        paper_run.column("tau_ref_shaped_nm"), paper_run.column("tau_ref_nm")
    )
    assert rep["torque_max_error_nm"] <= torque_error_bound_nm(paper)
    assert rep["torque_rms_error_nm"] <= 0.01 * rep["torque_range_nm"]  # the 1 % goal
    assert rep["alpha_m_rms_error"] <= 0.005  # feedforward alone (Fig. 12)
    assert rep["max_closed_loop_spectral_radius"] < 1.0
    assert rep["max_observer_spectral_radius"] < 1.0


def test_paper_scenario_observer_reconstructs_unmeasured_states(paper_run):
    """Figs. 10-11: α_P and q_U, never measured, follow the plant's truth."""
    rep = report(paper_run)
    assert rep["alpha_p_rms_estimation_error"] <= 0.005
    assert rep["q_u_rms_estimation_error_m3_per_s"] <= 0.1 * 1e-12 * 1.0e7  # 10 % at 10 MPa
    assert rep["tau_u_rms_estimation_error_nm"] <= 1.0


def test_paper_scenario_never_saturates(paper, paper_run):
    """The paper's trajectories avoid saturating the displacement units (Sect. 4.1)."""
    r = paper_run
    assert np.abs(r.column("alpha_p_true")).max() <= 0.9
    assert r.column("alpha_m_true").min() > paper.plant.eps_m
    assert r.column("alpha_m_true").max() <= 1.0
    assert np.abs(r.column("u_p_v")).max() < paper.model.u_p_limit_v
    assert np.abs(r.column("u_m_v")).max() < paper.model.u_m_limit_v


@pytest.mark.parametrize("name", ["mismatch", "mismatch_low"])
def test_mismatch_stays_stable_and_bounded(name, paper_run):
    """±20 % on C_H and leakage in the plant only: stable, and within the same bound."""
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    assert sc.plant.c_h_m3_per_pa != sc.model.c_h_m3_per_pa
    rep = report(simulate(sc))
    assert rep["max_closed_loop_spectral_radius"] < 1.0
    assert rep["torque_max_error_nm"] <= torque_error_bound_nm(sc)
    assert rep["torque_rms_error_nm"] <= 2 * report(paper_run)["torque_rms_error_nm"]


@pytest.mark.parametrize(
    ("reference_state", "generator", "share_of_range"),
    [(False, False, 0.05), (True, False, 0.01)],
    ids=["eq25_as_printed", "reference_state_without_generator"],
)
def test_variants_without_the_reference_generator_are_stable_and_track(
    paper, paper_run, reference_state, generator, share_of_range
):
    """Without the reference state feedforward the law is eq. (25) verbatim: still stable
    and tracking, with the ramp lag of a type-1 servo. With it but without the generator
    (x_r = [0, r/f_c], no u_r: the previous default) it tracks within 1 %, and the
    generator's feedforward does better on the same scenario."""
    weights = dataclasses.replace(
        paper.controller,
        reference_state_feedforward=reference_state,
        reference_generator=generator,
    )
    r = simulate(dataclasses.replace(paper, controller=weights))
    rep = report(r)
    assert rep["max_closed_loop_spectral_radius"] < 1.0
    assert rep["torque_rms_error_nm"] <= share_of_range * rep["torque_range_nm"]
    assert rep["torque_rms_error_nm"] > report(paper_run)["torque_rms_error_nm"]
    np.testing.assert_array_equal(r.column("tau_ref_shaped_nm"), r.column("tau_ref_nm"))


def test_same_seed_gives_byte_identical_report(paper, paper_run):
    assert report_text(simulate(paper)) == report_text(paper_run)
    other_seed = dataclasses.replace(paper, seed=paper.seed + 1)
    assert report_text(simulate(other_seed)) != report_text(paper_run)


def test_every_tick_solves_its_riccati_equations(paper, monkeypatch):
    """The warm-started solves of a real run satisfy eq. (23)/(41) to 1e-9 by the reference
    formula, on the equation each tick posed (compute_bench.watch_riccati) and the solution
    its tracker kept, and every solve that was given a start (all but the first of each
    design) kept it: no cold fallback."""
    worst, refused, cold = [], [], {}

    def before(kind, tracker, a, b):
        cold[kind] = tracker.cold_solves

    def after(kind, tracker, a, b):
        a_solved, p, _ = tracker.last
        assert np.array_equal(a_solved, a)
        worst.append(residual(a, b, tracker.q, tracker.r, p))
        refused.append(tracker.cold_solves > cold[kind])

    def watched(sc, *args):
        ctrl = scenario_controller(sc, *args)
        watch_riccati(ctrl, before, after)
        return ctrl

    monkeypatch.setattr(rigctl.sim, "scenario_controller", watched)
    simulate(dataclasses.replace(paper, duration_s=20.0))
    assert len(worst) == 2 * 400
    assert max(worst) <= 1e-9
    assert not any(refused)
