"""The project's shared vocabulary, defined once: the layout of the observer's state x̂,
the measurements the controller takes each tick, and the columns of a run's trace.

It imports nothing of the project, so every layer (the drivers, the virtual rig, the
laws, the runtime, the telemetry) may import it.
"""

from __future__ import annotations

from typing import NamedTuple

# x̂ = x_e = [α_P, α_M, Δp, ω_M, q_U, τ_U] of eq. (33): the index of each entry
ALPHA_P, ALPHA_M, DP, OMEGA_M, Q_U, TAU_U = range(6)
X_HAT_SIZE = 6
# the entries' names with their units, in that order (the recording's x_hat keys)
X_HAT_NAMES = ("alpha_p", "alpha_m", "dp_pa", "omega_m_rad_per_s", "q_u_m3_per_s", "tau_u_nm")


class Measurements(NamedTuple):
    """One tick's newest valid samples, in the order of ``HstController.step``'s
    arguments: Δp [Pa], ω_M [rad/s], ω_P [rad/s]."""

    dp_pa: float
    omega_m_rad_per_s: float
    omega_p_rad_per_s: float


# What the controller knows at tick k; the runtime logs the same columns.
CONTROL_COLUMNS = (
    "t_s",
    "tau_ref_nm",
    "alpha_m_ref",
    "omega_p_meas_rad_per_s",
    "dp_meas_pa",
    "omega_m_meas_rad_per_s",
    "tau_est_nm",
    # x̂ in X_HAT_NAMES order
    "alpha_p_est",
    "alpha_m_est",
    "dp_est_pa",
    "omega_m_est_rad_per_s",
    "q_u_est_m3_per_s",
    "tau_u_est_nm",
    "u_p_v",
    "u_m_v",
    "u_fb_v",
    "u_dc_v",
    "tau_ref_shaped_nm",
    "w_nm_s",
    "u_m_wanted_v",
)
# What only the plant knows at tick k; the virtual rig logs the same columns.
PLANT_COLUMNS = (
    "omega_p_rad_per_s",
    "tau_true_nm",
    # the plant's state [α_P, α_M, Δp, ω_M], the first four entries of x̂'s layout
    "alpha_p_true",
    "alpha_m_true",
    "dp_true_pa",
    "omega_m_true_rad_per_s",
    "q_u_true_m3_per_s",
    "tau_u_true_nm",
)
TRACE_COLUMNS = CONTROL_COLUMNS + PLANT_COLUMNS
COL = {name: i for i, name in enumerate(TRACE_COLUMNS)}
