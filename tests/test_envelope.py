"""The loop over the operating envelope: the shipped envelope scenarios held to the issue's
numbers, and generated steps and ramps at operating points no file names.

The numbers (rigctl/sim.py defines each): torque RMS error outside 1 s after the start and
each step (``settled``) ≤ 1 % of the torque range; no growing oscillation (the RMS of the
high-passed torque error over the run's last 2 s not above its RMS over the settled window
by more than half, nor above 1 % of the range); step overshoot ≤ 10 %; 2 % settling
≤ 1 s on the nominal plant; recovery from a saturation of u_P ≤ 1 s; 1 s S-ramps within
1 N·m.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import rigctl.control.sdre_pi
from rigctl.control.sdc import f_c
from rigctl.params import Reference, Scenario, load_scenario
from rigctl.sim import report, settled_mask, simulate, step_responses, torque_holdable

from .conftest import SCENARIOS

NOMINAL = ("steps", "ramps", "corner_low", "corner_high", "saturation")
MISMATCH = ("mismatch25_high", "mismatch25_low")
WITH_STEPS = ("steps", "corner_low", "mismatch25_high", "mismatch25_low")


@functools.cache
def run(name: str) -> dict:
    return report(simulate(load_scenario(SCENARIOS / f"{name}.toml")))


def assert_no_growing_oscillation(rep: dict) -> None:
    tail, settled = (
        rep["torque_error_highpass_rms_tail_nm"],
        rep["torque_error_highpass_rms_settled_nm"],
    )
    assert tail <= 1.5 * settled + 1e-3, rep["scenario"]
    assert tail <= 0.01 * rep["torque_range_nm"], rep["scenario"]


@pytest.mark.parametrize("name", [n for n in NOMINAL + MISMATCH if n != "saturation"])
def test_settled_torque_error_within_one_percent_of_range(name):
    assert run(name)["torque_rms_error_settled_percent_of_range"] <= 1.0


@pytest.mark.parametrize("name", NOMINAL + MISMATCH)
def test_no_growing_oscillation(name):
    assert_no_growing_oscillation(run(name))


@pytest.mark.parametrize("name", WITH_STEPS)
def test_steps_overshoot_at_most_ten_percent(name):
    rep = run(name)
    assert rep["steps"] >= 2
    assert rep["step_overshoot_max_percent"] <= 10.0


@pytest.mark.parametrize("name", ["steps", "corner_low"])
def test_nominal_steps_settle_within_a_second(name):
    rep = run(name)
    assert all(s["settled"] for s in rep["step_responses"])
    assert rep["step_settling_max_s"] <= 1.0


def test_ramps_track_within_one_newton_metre():
    rep = run("ramps")
    assert rep["steps"] == 0  # every change is a 1 s S-ramp, so all but the start counts
    assert rep["torque_max_error_settled_nm"] <= 1.0


def test_saturation_recovers_within_a_second():
    """u_P sits at its limit for seconds; once the reference is reachable the torque is in
    its band within 1 s."""
    sc = load_scenario(SCENARIOS / "saturation.toml")
    r = simulate(sc)
    rep = report(r)
    assert rep["ticks_u_p_saturated"] >= 100
    (step,) = rep["step_responses"]
    assert step["saturated_before"] and step["settled"]
    assert step["settling_s"] <= 1.0
    after = r.column("t_s") >= step["t_s"] + 1.0
    error = r.column("tau_true_nm")[after] - r.column("tau_ref_nm")[after]
    assert np.sqrt(np.mean(error**2)) <= 0.01 * rep["torque_range_nm"]


def test_recovery_is_the_anti_windups_doing(monkeypatch):
    """The same run with the integral always integrating (no anti-windup) does not recover
    within the second: the test above can fail."""
    plain = rigctl.control.sdre_pi.SdrePiFeedback.integrate

    def always(self, torque_ref_nm, torque_nm, saturation=0, k_w_w=0.0):
        return plain(self, torque_ref_nm, torque_nm)

    monkeypatch.setattr(rigctl.control.sdre_pi.SdrePiFeedback, "integrate", always)
    rep = report(simulate(load_scenario(SCENARIOS / "saturation.toml")))
    (step,) = rep["step_responses"]
    assert step["settling_s"] > 1.0


def test_motor_gain_error_stays_stable_and_bounded():
    """k_M 25 % low: α_M is not measured, so the torque is f_c(α_M,true)/f_c(α_M,model) of
    what the loop regulates. Held to stability and to that static factor, not to 1 %."""
    sc = load_scenario(SCENARIOS / "motor_gain25.toml")
    r = simulate(sc)
    rep = report(r)
    assert_no_growing_oscillation(rep)
    assert rep["ticks_u_p_saturated"] == 0
    alpha = sc.alpha_m_ref(0.0)
    ratio = f_c(alpha * sc.plant.k_m_per_v / sc.model.k_m_per_v, sc.model) / f_c(alpha, sc.model)
    hold = settled_mask(r)
    tau, ref = r.column("tau_true_nm")[hold], r.column("tau_ref_nm")[hold]
    assert np.abs(tau - ratio * ref).max() <= 0.02 * ref.max()


# ----------------------------------------------------------------- generated cases


def generated(paper: Scenario, tau: Reference, alpha_m: float, omega_p: float, seed: int):
    return dataclasses.replace(
        paper, name="generated", duration_s=tau.t_s[-1] + 2.5, seed=seed, tau_m_ref_nm=tau,
        alpha_m_ref=Reference.constant(alpha_m), omega_p_rad_per_s=Reference.constant(omega_p),
    )  # fmt: skip


def check_step(paper: Scenario, alpha_m: float, omega_p: float, lo: float, hi: float, seed: int):
    """Hold lo for 3 s, step to hi: overshoot ≤ 10 %, settled within 1 s."""
    tau = Reference((0.0, 3.0, 3.001), (lo, lo, hi))
    (step,) = step_responses(simulate(generated(paper, tau, alpha_m, omega_p, seed)))
    assert step.overshoot_percent <= 10.0, step
    assert step.settled and step.settling_s <= 1.0, step


def check_ramp(paper: Scenario, alpha_m: float, omega_p: float, a: float, b: float, seed: int):
    """Hold a for 3 s, a 1 s S-ramp to b: the torque within 1 N·m of it throughout."""
    tau = Reference((0.0, 3.0, 4.0), (a, a, b))
    rep = report(simulate(generated(paper, tau, alpha_m, omega_p, seed)))
    assert rep["steps"] == 0
    assert rep["torque_max_error_settled_nm"] <= 1.0, rep["torque_max_error_settled_nm"]


GRID = list(itertools.product((0.3, 0.5, 0.75, 1.0), (100.0, 145.0, 190.0)))
STEPS = ((5, 10), (10, 5), (10, 25), (25, 10), (5, 45), (45, 5), (20, 40), (40, 20))
RAMPS = ((10, 45), (45, 10), (20, 30))


def grid_cases(pairs):
    """Every (α_M, ω_P, from, to) of the grid whose torques the pump's flow allows."""
    paper = load_scenario(SCENARIOS / "paper.toml")
    return [
        pytest.param(am, wp, a, b, id=f"alpha_m={am}-omega_p={wp:g}-{a}to{b}")
        for (am, wp), (a, b) in itertools.product(GRID, pairs)
        if torque_holdable(paper.model, max(a, b), am, wp)
    ]


@pytest.mark.parametrize(("alpha_m", "omega_p", "lo", "hi"), grid_cases(STEPS))
def test_grid_steps_overshoot_and_settle(paper, alpha_m, omega_p, lo, hi):
    check_step(paper, alpha_m, omega_p, lo, hi, seed=3)


@pytest.mark.parametrize(("alpha_m", "omega_p", "a", "b"), grid_cases(RAMPS))
def test_grid_s_ramps_track_within_one_newton_metre(paper, alpha_m, omega_p, a, b):
    check_ramp(paper, alpha_m, omega_p, a, b, seed=3)


operating_point = st.tuples(
    st.floats(0.3, 1.0),  # α_M
    st.floats(100.0, 190.0),  # ω_P
    st.integers(0, 2**16),  # noise seed
)


@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    point=operating_point,
    level=st.floats(5.0, 45.0),
    size=st.floats(5.0, 40.0),
    up=st.booleans(),
)
def test_generated_steps_overshoot_and_settle(paper, point, level, size, up):
    """A step of 5-40 N·m from a held level, anywhere in the envelope the pump's flow
    allows."""
    alpha_m, omega_p, seed = point
    lo, hi = (level, level + size) if up else (level + size, level)
    assume(max(lo, hi) <= 50.0 and torque_holdable(paper.model, max(lo, hi), alpha_m, omega_p))
    check_step(paper, alpha_m, omega_p, lo, hi, seed)


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(point=operating_point, a=st.floats(10.0, 45.0), b=st.floats(10.0, 45.0))
def test_generated_s_ramps_track_within_one_newton_metre(paper, point, a, b):
    """A 1 s S-ramp between two levels in 10-45 N·m, anywhere the pump's flow allows."""
    alpha_m, omega_p, seed = point
    assume(abs(a - b) >= 5.0 and torque_holdable(paper.model, max(a, b), alpha_m, omega_p))
    check_ramp(paper, alpha_m, omega_p, a, b, seed)
