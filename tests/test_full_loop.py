"""The complete loop linearised at its trims (rigctl.analysis.full_loop): the linearisation
predicts what the nonlinear loop does with a small kick, the map stays within its bound off
the grid and for random plant mismatches, and the high corner of the envelope holds."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rigctl.analysis.full_loop
import rigctl.control.observer
from rigctl.analysis.full_loop import (
    MISMATCHES,
    PARAMETER_GROUPS,
    RHO_MAX,
    Mismatch,
    linearise,
    load_eigenvalue,
    set_controller_state,
    state_scale,
    top_torque,
)
from rigctl.control.controller import HstController
from rigctl.control.sdc import f_2, f_3, f_pump
from rigctl.params import load_scenario
from rigctl.sim import simulate
from virtual_rig.plant import HstPlant

from .conftest import SCENARIOS

T_S = 0.05
CORNER = (1.0, 190.0, 45.0)  # issue 11: α_M = 1, top pump speed, 45 N·m


def euler_observer_model(x_e, omega_p, t_s, p):
    """Eq. (38) as printed, explicit Euler on every row: the observer before issue 11."""
    alpha_p, alpha_m, _, omega_m = x_e[:4]
    a = np.eye(6)
    a[0, 0] -= t_s / p.t_up_s
    a[1, 1] -= t_s / p.t_um_s
    a[2, 0] = t_s * f_pump(alpha_p, omega_p, p)
    a[2, 1] = t_s * f_2(alpha_m, omega_m, p)
    a[2, 4] = -t_s / p.c_h_m3_per_pa
    a[3, 2] = t_s * f_3(alpha_m, p)
    a[3, 3] -= t_s * p.d_v_nm_s_per_rad / p.j_v_kg_m2
    a[3, 5] = -t_s / p.j_v_kg_m2
    b = np.zeros((6, 2))
    b[0, 0] = t_s * p.k_p_per_v / p.t_up_s
    b[1, 1] = t_s * p.k_m_per_v / p.t_um_s
    return a, b


@pytest.fixture
def euler_observer(monkeypatch):
    """The observer as eq. (38) and (33) print it: Euler throughout, q_U a pure random
    walk (no known leakage input)."""
    for module in (rigctl.control.observer, rigctl.analysis.full_loop):
        monkeypatch.setattr(module, "observer_model", euler_observer_model)
    monkeypatch.setattr(rigctl.control.observer, "leakage_change", lambda *_: 0.0)


def kicked_run(plant, model, weights, lin, kick, ticks):
    """The nonlinear loop, written out as sim.simulate runs it (noise and quantisation
    off), from the trim plus ``kick``: the deviation from the trim at every tick."""
    alpha_m_ref, omega_p, tau_ref = lin.point
    z0 = lin.z + kick
    ctrl = HstController(model, weights, T_S, alpha_m_ref, z0[4:10])
    set_controller_state(ctrl, z0[4:])
    rig = HstPlant(plant, tuple(z0[:4]), seed=0)
    out = []
    for _ in range(ticks):
        c = ctrl.step(rig.x[2], rig.x[3], omega_p, tau_ref, alpha_m_ref)
        rig.step(c.u_p_v, c.u_m_v, omega_p, T_S)
        state = [*ctrl.observer.x_hat, ctrl.feedback.w_nm_s, ctrl.compensator.v_prev]
        out.append(np.array([*rig.x, *state, alpha_m_ref]) - lin.z)
    return np.array(out)


def modal_amplitude(lin, deviations):
    """η(k) = w' δz(k) on the left eigenvector of the dominant controlled mode: exactly
    λ^k η(0) for the linearised loop."""
    eig, left = np.linalg.eig(lin.jacobian.T)
    w = left[:, np.argmin(np.abs(eig - lin.dominant))]
    return deviations @ w


# --------------------------------------------------------------------------- the linearisation


@pytest.mark.parametrize(
    ("case", "point"),
    [
        ("nominal", CORNER),
        ("nominal", (0.25, 100.0, 20.0)),
        ("C_H, J_V, leakage, friction -25%", (0.6, 160.0, 50.0)),
        ("T_uP -25%", (1.0, 190.0, 70.0)),
    ],
)
def test_linearisation_predicts_a_small_kick_of_the_nonlinear_loop(paper, case, point):
    model, weights = paper.model, paper.controller
    plant = next(c for c in MISMATCHES if c.name == case).apply(model)
    lin = linearise(plant, model, weights, T_S, point)
    scale = state_scale(model)
    assert lin.residual <= 1e-10
    # a kick in every state at once: the whole trajectory is J^k δz(0)
    kick = 1e-5 * scale * np.random.default_rng(3).uniform(-1.0, 1.0, len(scale))
    if not plant.eps_m < lin.z[1] < 1.0:
        # α_M on its stop moves one way only; its row (fed by the feedforward alone) is
        # upstream of the rest, so the spectrum does not depend on it, but a kick would
        kick[[1, 12]] = 0.0
    sim = kicked_run(plant, model, weights, lin, kick, 80)
    pred = np.array([np.linalg.matrix_power(lin.jacobian, k + 1) @ kick for k in range(80)])
    err = np.abs((sim - pred) / scale).max()
    assert err <= 2e-3 * np.abs(pred / scale).max()
    # the dominant controlled mode alone: its amplitude decays at |λ| per tick
    eig, right = np.linalg.eig(lin.jacobian)
    v = right[:, np.argmin(np.abs(eig - lin.dominant))]
    kick = 1e-5 * (v / np.abs(v / scale).max()).real
    eta = modal_amplitude(lin, kicked_run(plant, model, weights, lin, kick, 60))
    ratio = np.abs(eta[-1] / eta[19]) ** (1 / 40)
    assert ratio == pytest.approx(abs(lin.dominant), abs=2e-3)
    assert abs(lin.dominant) <= RHO_MAX


def test_the_load_mode_is_the_speed_left_to_the_load(paper):
    """With the torque held the speed follows (1.1 J_V) dω/dt = τ - d_V ω - τ_f(ω): the
    eigenvalue of that ODE is one of the loop's, for every plant, and along its eigenvector
    the speed moves while Δp, with α_M the torque, does not."""
    model = paper.model
    for case in MISMATCHES:
        plant = case.apply(model)
        lin = linearise(plant, model, paper.controller, T_S, (0.8, 150.0, 35.0))
        assert lin.load_index >= 0
        predicted = load_eigenvalue(plant, lin.z[3], T_S)
        # within 5 % of its rate: with the servo gains mismatched the loop holds the
        # estimated torque, whose error drifts a little with the speed
        assert abs(lin.eigenvalues[lin.load_index] - predicted) <= 0.05 * (1.0 - predicted)
        v = np.linalg.eig(lin.jacobian)[1][:, lin.load_index]
        torque = plant.v_m_m3_per_rad * np.sin(plant.alpha_m_max_rad * lin.z[1]) * abs(v[2])
        assert torque <= 0.05 * plant.d_v_nm_s_per_rad * abs(v[3])  # τ stays, ω_M moves


def test_the_euler_observer_of_eq_38_makes_the_corner_oscillate_at_5_6_hz(paper, euler_observer):
    """Issue 11's limit cycle, found by the linearisation and confirmed by the nonlinear
    loop: with eq. (38) by Euler on every row, the corner has a mode outside the unit
    circle at 5.6 Hz, and a small kick grows at its rate."""
    model, weights = paper.model, paper.controller
    lin = linearise(model, model, weights, T_S, CORNER)
    mode = lin.dominant
    assert abs(mode) > 1.0
    assert abs(np.angle(mode)) / (2 * np.pi * T_S) == pytest.approx(5.6, abs=0.2)
    eig, right = np.linalg.eig(lin.jacobian)
    v = right[:, np.argmin(np.abs(eig - mode))]
    kick = 1e-6 * (v / np.abs(v / state_scale(model)).max()).real
    eta = modal_amplitude(lin, kicked_run(model, model, weights, lin, kick, 100))
    assert np.abs(eta[-1] / eta[39]) ** (1 / 60) == pytest.approx(abs(mode), abs=2e-3)
    assert np.abs(eta[-1]) > np.abs(eta[39])


def test_a_trim_beyond_the_pumps_flow_is_refused(paper):
    model = paper.model
    top = float(top_torque(model, model, np.array([1.0]), np.array([100.0]))[0])
    with pytest.raises(ValueError, match="more flow than the pump has"):
        linearise(model, model, paper.controller, T_S, (1.0, 100.0, 1.1 * top / 0.95))


# --------------------------------------------------------------------------- the space


@settings(max_examples=25, deadline=None)
@given(
    alpha_m=st.floats(0.25, 1.0),
    omega_p=st.floats(100.0, 190.0),
    share=st.floats(0.0, 1.0),
    factors=st.lists(st.floats(0.75, 1.25), min_size=len(PARAMETER_GROUPS),
                     max_size=len(PARAMETER_GROUPS)),
)  # fmt: skip
def test_off_grid_trims_of_randomly_mismatched_plants_stay_within_the_bound(
    paper, alpha_m, omega_p, share, factors
):
    """Any operating point of the envelope, any plant within ±25 % on every parameter at
    once: the controlled modes stay inside ρ = 0.97."""
    model = paper.model
    case = Mismatch(
        "random",
        tuple(
            (name, f)
            for group, f in zip(PARAMETER_GROUPS.values(), factors, strict=True)
            for name in group
        ),
    )
    plant = case.apply(model)
    tau = share * float(top_torque(plant, model, np.array([alpha_m]), np.array([omega_p]))[0])
    lin = linearise(plant, model, paper.controller, T_S, (alpha_m, omega_p, tau))
    assert lin.residual <= 1e-9
    assert lin.rho_controlled <= RHO_MAX


# --------------------------------------------------------------------------- the corner


def high_passed_error(run):
    """The torque error less its 1 s moving mean: what oscillates, not what drifts."""
    err = run.column("tau_true_nm") - run.column("tau_ref_nm")
    n = round(1.0 / run.scenario.t_s_s)
    return err[n:] - np.convolve(err, np.ones(n) / n, mode="valid")[:-1], n


def window_rms(x, t, lo, hi):
    return float(np.sqrt(np.mean(x[(t >= lo) & (t < hi)] ** 2)))


def corner_windows(run):
    hp, n = high_passed_error(run)
    t = run.column("t_s")[n:]
    end = run.scenario.duration_s
    return window_rms(hp, t, 10.0, 15.0), window_rms(hp, t, end - 5.0, end)


def test_corner_high_holds_without_a_growing_oscillation():
    sc = load_scenario(SCENARIOS / "corner_high.toml")
    assert sc.alpha_m_ref(sc.duration_s) == 1.0
    assert sc.omega_p_rad_per_s(0.0) == sc.model.omega_p_max_rad_per_s
    run = simulate(sc)
    early, late = corner_windows(run)
    # the torque-equivalent of the Δp sensor's noise at full angle: what noise alone makes
    noise = sc.plant.dp_noise_pa * sc.model.v_m_m3_per_rad * np.sin(sc.model.alpha_m_max_rad)
    assert late <= 1.5 * early  # not growing
    assert late <= 2.0 * noise  # noise, not a cycle
    t = run.column("t_s")
    err = (run.column("tau_true_nm") - run.column("tau_ref_nm"))[t >= 7.0]
    assert np.sqrt(np.mean(err**2)) <= 0.01 * 45.0  # 1 % of the range once held
    assert np.abs(run.column("u_p_v")).max() < sc.model.u_p_limit_v


def test_corner_high_with_the_euler_observer_grows_into_a_limit_cycle(euler_observer):
    """The same metric on the observer before issue 11: it catches the cycle."""
    sc = load_scenario(SCENARIOS / "corner_high.toml")
    run = simulate(sc)
    early, late = corner_windows(run)
    assert late > 3.0 * early
    assert late > 1.0
