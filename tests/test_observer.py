"""The SDRE observer (eq. 33-42) converges on the true nonlinear plant from a wrong start."""

import numpy as np

from rigctl.control.observer import SdreObserver
from virtual_rig.plant import HstPlant

T_S = 0.05


def test_converges_from_wrong_initial_state(paper):
    rig = paper.model
    plant = HstPlant(rig, (0.35, 0.8, 8.0e6, 60.0), seed=11)
    # every state wrong, the unmeasured ones grossly: α_P off by 0.3, α_M by 0.15
    wrong = np.array([0.05, 0.95, 4.0e6, 40.0, 0.0, 0.0])
    obs = SdreObserver(rig, paper.controller, T_S, wrong)
    errors = []
    for k in range(300):  # 15 s, with slowly moving open-loop inputs
        u = np.array([3.5 + 0.5 * np.sin(0.3 * k * T_S), 8.0])
        dp, om = plant.measure()
        q_u, tau_u = plant.disturbances(150.0)
        errors.append(obs.x_hat - np.array([*plant.x, q_u, tau_u]))
        obs.update(u, np.array([dp, om]), 150.0)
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
