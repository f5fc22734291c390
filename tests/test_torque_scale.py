"""The torque's scale is not in the rig's measurements (README, "Baselines and robustness
campaigns"; docs/identification.md): two plants of the campaign's ±25 % box, one with the
motor servo's gain k_M at 0.8, the other with k_M nominal and k_P, leakage, C_H, d_V,
Coulomb friction and J_V all at 1/0.8, obey eq. (9) + (43) scaled by one factor but for
the sin and tan curvature. Under the same controller and sensor noise their Δp and ω_M
agree to a fraction of a per cent while their torques differ by 20 %, so no law fed by Δp
and ω_M can hold the torque on both: what a campaign's k_M costs is a measurement, or
commissioning (rigctl campaign --identify), not a gain."""

import dataclasses

import numpy as np
import pytest

from rigctl.identify.fit import COMMON_SCALE
from rigctl.sim import simulate

MU = 0.8  # k_M of the first plant; the second's others at 1/MU = 1.25, the box's edge
OTHERS = tuple(n for n in COMMON_SCALE if n != "k_m_per_v")


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("controller", ["full", "gs_pi"])
def test_plants_a_common_scale_apart_measure_alike_and_differ_in_torque(paper, controller):
    p = paper.plant
    low_gain = dataclasses.replace(p, k_m_per_v=p.k_m_per_v * MU)
    scaled = dataclasses.replace(p, **{n: getattr(p, n) / MU for n in OTHERS})
    a, b = (simulate(dataclasses.replace(paper, plant=plant, controller_name=controller))
            for plant in (low_gain, scaled))  # fmt: skip
    assert _relative(a.column("dp_meas_pa"), b.column("dp_meas_pa")) < 0.005
    assert _relative(a.column("omega_m_meas_rad_per_s"), b.column("omega_m_meas_rad_per_s")) < 0.02
    assert _relative(a.column("u_p_v"), b.column("u_p_v")) < 0.05
    assert _relative(a.column("tau_est_nm"), b.column("tau_est_nm")) < 0.005
    loaded = a.column("t_s") >= 2.0
    ratio = a.column("tau_true_nm")[loaded] / b.column("tau_true_nm")[loaded]
    assert np.median(ratio) == pytest.approx(MU, abs=0.01)
