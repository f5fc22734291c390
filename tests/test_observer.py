"""The SDRE observer (eq. 33-42) converges on the true nonlinear plant from a wrong start."""

import numpy as np
import pytest

from rigctl.control.observer import SdreObserver, observer_model
from virtual_rig.plant import HstPlant

T_S = 0.05


def test_converges_from_wrong_initial_state(paper):
    rig = paper.model
    plant = HstPlant(rig, (0.35, 0.8, 8.0e6, 60.0), seed=11)
    # every state wrong, the unmeasured ones grossly: α_P off by 0.3, α_M by 0.15
    wrong = np.array([0.05, 0.95, 4.0e6, 40.0, 0.0, 0.0])
    obs = SdreObserver(rig, paper.controller, T_S, wrong)
    errors, corrected = [], []
    for k in range(300):  # 15 s, with slowly moving open-loop inputs
        u = np.array([3.5 + 0.5 * np.sin(0.3 * k * T_S), 8.0])
        dp, om = plant.measure()
        q_u, tau_u = plant.disturbances(150.0)
        truth = np.array([*plant.x, q_u, tau_u])
        correction = obs.correct((dp, om), 150.0)
        errors.append(obs.x_hat - truth)
        corrected.append(correction.x_hat - truth)
        obs.predict(*u)
        plant.step(*u, 150.0, T_S)
    e0, late = np.abs(errors[0]), np.abs(np.array(errors[200:])).max(axis=0)
    assert e0[0] > 0.25 and e0[1] > 0.1
    # after 10 s: α_P within 0.01, α_M within 0.01, Δp within 0.1 MPa, ω_M within 0.3 rad/s,
    # τ_U within 1 N·m of the 7 N·m friction. q_U and α_P enter eq. (9) only through the Δp
    # row, so the Euler model's small α_P bias shows up in q̂_U: allow the pump flow of a
    # 1e-3 swashplate error, 2 V_P ω_P α_Pmax · 1e-3 (~1.3e-6 m³/s, ~15 % of the leakage).
    q_u_tol = 2 * rig.v_p_m3_per_rad * 150.0 * rig.alpha_p_max_rad * 1e-3
    limits = np.array([0.01, 0.01, 1e5, 0.3, q_u_tol, 1.0])
    assert (late < limits).all(), late / limits
    # the corrected estimate x̂(k|k) the laws use: as close, and Δp within the sensor noise
    late_corrected = np.abs(np.array(corrected[200:])).max(axis=0)
    assert (late_corrected < limits).all(), late_corrected / limits
    assert late_corrected[2] < 5.0 * paper.plant.dp_noise_pa


def test_one_step_prediction_sees_a_command_move_the_pressure_within_its_step(paper):
    """Eq. (38) with the lags discretised exactly: over the envelope, the Δp that a u_P
    pulse moves by the next sample (the swashplate travels within the step) is predicted
    to 3 %. Explicit Euler predicts none of it, and the α_P step 27 % too large."""
    rig = paper.model
    rng = np.random.default_rng(4)
    for _ in range(40):
        ap, am = rng.uniform(-0.9, 0.9), rng.uniform(rig.eps_m, 1.0)
        dp, om = rng.uniform(0.0, 3e7), rng.uniform(0.0, 150.0)
        wp = rng.uniform(rig.omega_p_min_rad_per_s, rig.omega_p_max_rad_per_s)
        u = np.array([rng.uniform(-8.0, 8.0), am / rig.k_m_per_v])

        def plant_after(du, x=(ap, am, dp, om), u=u, wp=wp):
            plant = HstPlant(rig, x, seed=0)
            plant.step(u[0] + du, u[1], wp, T_S)
            return np.array(plant.x)

        true = (plant_after(1e-3) - plant_after(-1e-3)) / 2e-3  # per volt of u_P
        _, b_ed = observer_model(np.array([ap, am, dp, om, 0.0, 0.0]), wp, T_S, rig)
        assert b_ed[0, 0] == pytest.approx(true[0], rel=1e-3)
        assert b_ed[2, 0] == pytest.approx(true[2], rel=0.03)
        assert T_S * rig.k_p_per_v / rig.t_up_s > 1.25 * true[0]  # what Euler would give
