"""The virtual plant: eq. (9) + (43), its integrator step, and its end stops."""

import dataclasses

import numpy as np
import pytest

from virtual_rig.plant import HstPlant, derivative, disturbances

T_S = 0.05


def drive(plant, ticks, inputs):
    states = []
    for k in range(ticks):
        plant.step(*inputs(k), T_S)
        states.append(plant.x)
    return np.array(states)


def paper_like_inputs(k):
    t = k * T_S
    return 3.0 + 2.0 * np.sin(0.4 * t), 7.0 + 2.0 * np.sin(0.25 * t), 150.0 + 20 * np.sin(0.1 * t)


def test_step_matches_ten_times_finer_step(rig):
    """The 10 ms RK4 step against 1 ms over 40 s of varying inputs, from rest (friction's
    stiff zero crossing included)."""
    coarse = drive(HstPlant(rig, (0.0, 0.8, 0.0, 0.0), seed=0), 800, paper_like_inputs)
    fine = drive(
        HstPlant(rig, (0.0, 0.8, 0.0, 0.0), seed=0, max_substep_s=0.001), 800, paper_like_inputs
    )
    scale = np.abs(fine).max(axis=0)
    assert (np.abs(coarse - fine).max(axis=0) / scale < 1e-5).all()


def test_inertial_disturbance_is_solved_algebraically(rig):
    """dω/dt satisfies eq. (8) with τ_U = 0.1 J_V dω/dt + 7 tanh(ω/0.1) exactly."""
    x = (0.4, 0.7, 1.2e7, 35.0)
    d = derivative(x, 4.0, 7.0, 150.0, rig)
    torque = rig.v_m_m3_per_rad * np.sin(rig.alpha_m_max_rad * x[1]) * x[2]
    friction = rig.coulomb_nm * np.tanh(x[3] / rig.coulomb_omega_rad_per_s)
    tau_u = rig.tau_u_inertia_ratio * rig.j_v_kg_m2 * d[3] + friction
    assert rig.j_v_kg_m2 * d[3] + rig.d_v_nm_s_per_rad * x[3] == pytest.approx(torque - tau_u)
    q_u, tau_u_plant = disturbances(x, 150.0, rig)
    assert tau_u_plant == pytest.approx(tau_u, rel=1e-14)
    assert q_u == rig.leak_m3_per_s_pa * x[2]


def test_end_stops(rig):
    plant = HstPlant(rig, (0.9, 0.3, 0.0, 0.0), seed=0)
    for _ in range(40):
        plant.step(10.0 + 5.0, -10.0, 150.0, T_S)  # drive both units hard into their stops
    assert plant.x[0] == 1.0
    assert plant.x[1] == rig.eps_m


def test_noise_is_seeded(rig):
    noisy = dataclasses.replace(rig, dp_noise_pa=1e5)
    a = [HstPlant(noisy, (0, 1, 0, 0), seed=4).measure() for _ in range(2)]
    b = HstPlant(noisy, (0, 1, 0, 0), seed=5).measure()
    assert a[0] == a[1] and a[0] != b
