"""The complete loop linearised at its trims (rigctl.analysis.full_loop): the linearisation
predicts what the nonlinear loop does with a small kick, the map stays within its bound off
the grid and for random plant mismatches, and the high corner of the envelope holds."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rigctl.analysis.full_loop
import rigctl.control.controller
from rigctl.analysis.full_loop import (
    BOX_CORNERS,
    MISMATCHES,
    PARAMETER_GROUPS,
    RHO_MAX,
    Mismatch,
    corner_named,
    envelope_points,
    linearise,
    load_eigenvalue,
    set_controller_state,
    state_scale,
    top_torque,
)
from rigctl.control.controller import HstController
from rigctl.control.observer import C_M, Correction, SdreObserver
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


def prediction_to_the_laws(monkeypatch):
    """Fig. 6 as printed: the laws get the observer's prediction x̂(k) of eq. (39), not the
    estimate x̂(k|k) corrected by this tick's measurement; the observer itself unchanged."""
    correct = SdreObserver.correct

    def predicted(self, y_m, omega_p):
        return correct(self, y_m, omega_p)._replace(x_hat=self.x_hat)

    monkeypatch.setattr(SdreObserver, "correct", predicted)


class PrintedObserver(SdreObserver):
    """The observer before issue 11, as eq. (38), (33) and Fig. 6 print it, in numpy:
    Euler on every row, q_U a pure random walk (no known leakage input), the laws given
    the prediction x̂(k). Its gains are the dual DARE's of its own A_ed."""

    def correct(self, y_m, omega_p):
        a_ed, b_ed = euler_observer_model(self.x_hat, omega_p, self._t_s, self._p)
        h, _ = self.gains(a_ed)
        self._step = (a_ed, b_ed, h, np.asarray(y_m) - self.x_hat[2:4])
        return Correction(self.x_hat, h)

    def predict(self, u_p_v, u_m_v):
        a_ed, b_ed, h, innovation = self._step
        self.x_hat = a_ed @ self.x_hat + b_ed @ np.array([u_p_v, u_m_v]) + h @ innovation
        return a_ed - h @ C_M


def printed_observer(monkeypatch, *modules):
    """Controllers built from here on observe with PrintedObserver, and ``modules``'
    analyses (their trims, the LMIs) use its eq. (38)."""
    monkeypatch.setattr(rigctl.control.controller, "SdreObserver", PrintedObserver)
    for module in modules:
        monkeypatch.setattr(module, "observer_model", euler_observer_model)


@pytest.fixture
def euler_observer(monkeypatch):
    """The observer before issue 11 (PrintedObserver) in every controller and trim."""
    printed_observer(monkeypatch, rigctl.analysis.full_loop)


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
        (BOX_CORNERS[1], (1.0, 190.0, 60.0)),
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
    the speed moves while the torque barely does. With a servo gain mismatched the loop
    holds the estimated torque, and the true one drifts with the speed by dτ/dω along the
    mode; linearised, (1.1 J_V) dδω/dt = (dτ/dω - d_V - τ_f') δω, which is the eigenvalue."""
    model = paper.model
    for case in MISMATCHES:
        plant = case.apply(model)
        lin = linearise(plant, model, paper.controller, T_S, (0.8, 150.0, 35.0))
        assert lin.load_index >= 0
        inertia = (1.0 + plant.tau_u_inertia_ratio) * plant.j_v_kg_m2
        damping = -np.log(load_eigenvalue(plant, lin.z[3], T_S)) / T_S * inertia  # d_V + τ_f'
        v = np.linalg.eig(lin.jacobian)[1][:, lin.load_index].real
        v = v / v[3]  # per rad/s of ω_M
        x = plant.alpha_m_max_rad * lin.z[1]
        drift = plant.v_m_m3_per_rad * (
            np.sin(x) * v[2] + np.cos(x) * plant.alpha_m_max_rad * lin.z[2] * v[1]
        )  # dτ/dω along the mode
        rate = -np.log(lin.eigenvalues[lin.load_index].real) / T_S * inertia
        assert rate == pytest.approx(damping - drift, rel=1e-3)
        # τ stays, ω_M moves: the drift within 5 % of the load's damping (0.9 % at most on
        # the one-sign plants); 10 % on the box corners, of which one (k_M +25 %, k_P -25 %)
        # holds α_M on its stop 25 % beyond the model's angle, unmeasured: 8.2 %
        assert abs(drift) <= (0.1 if case.name in BOX_CORNERS else 0.05) * damping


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


def test_the_stiff_pump_path_corner_holds_and_fails_with_the_laws_on_the_prediction(
    paper, monkeypatch
):
    """The box corner with the pump path stiffer, faster and stronger than the model
    (C_H -25 %, T_uP -25 %, k_P +25 %, ~1.7x the loop gain; the rest at the signs the scan
    found worst), which the one-sign cases miss: within the bound on a coarse grid of the
    envelope's upper half. With the laws on the prediction x̂(k) of eq. (39), as Fig. 6
    prints it, the same corner has a 4.2 Hz mode outside the unit circle: the test would
    see the mechanism come back."""
    model, weights = paper.model, paper.controller
    case = corner_named(BOX_CORNERS[1])
    assert {"C_H-", "T_uP-", "k_P+"} <= set(case.name.split())
    plant = case.apply(model)
    points = [p for p in envelope_points(plant, model, (3, 2, 3)) if p[0] > 0.5]
    assert len(points) == 12 and max(p[2] for p in points) > 60.0
    for point in points:
        lin = linearise(plant, model, weights, T_S, tuple(point))
        assert lin.residual <= 1e-9
        assert lin.rho_controlled <= RHO_MAX, point
    prediction_to_the_laws(monkeypatch)
    lin = linearise(plant, model, weights, T_S, tuple(points[-1]))
    assert tuple(points[-1][:2]) == (1.0, model.omega_p_max_rad_per_s)
    assert abs(lin.dominant) > 1.05
    assert abs(np.angle(lin.dominant)) / (2 * np.pi * T_S) == pytest.approx(4.2, abs=0.3)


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
