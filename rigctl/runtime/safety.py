"""The runtime's safety vocabulary: states, causes, and the checks on estimates."""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING

import numpy as np

from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M

if TYPE_CHECKING:
    from rigctl.params import RigParams


class SafetyState(enum.IntEnum):
    """As in the heartbeat frame's HB_STATE."""

    INIT = 0
    ARMED = 1
    RUNNING = 2
    SAFE_STOP = 3
    FAULT = 4


class Cause(enum.IntEnum):
    """Why the loop left RUNNING: the heartbeat's HB_FAULT and the process exit code."""

    NONE = 0
    RIG_LOST = 3  # a sensor without new valid frames
    SENSOR_STUCK = 4
    NUMERICAL = 5  # observer or SDRE failure, or an implausible estimate
    BUS_ERROR = 6
    SECOND_SENDER = 7  # another node sends with the controller's or a sensor's frame id
    INTERNAL = 70  # a defect of rigctl itself (sysexits' EX_SOFTWARE), caught in the loop


class SafetyFault(RuntimeError):
    def __init__(self, cause: Cause, message: str) -> None:
        super().__init__(message)
        self.cause = cause


def plausibility_error(x_hat: np.ndarray, p: RigParams) -> str | None:
    """Why an estimate is outside the physical envelope (25 % beyond the rig's limits)."""
    span = p.omega_m_max_rad_per_s - p.omega_m_min_rad_per_s
    limits = (
        ("α_P", x_hat[ALPHA_P], -1.25, 1.25),
        ("α_M", x_hat[ALPHA_M], p.eps_m - 0.25, 1.25),
        ("Δp", x_hat[DP], -1.25 * p.dp_max_pa, 1.25 * p.dp_max_pa),
        ("ω_M", x_hat[OMEGA_M], p.omega_m_min_rad_per_s - 0.25 * span,
         p.omega_m_max_rad_per_s + 0.25 * span),
    )  # fmt: skip
    if not np.isfinite(x_hat).all():
        return f"estimate not finite: {x_hat}"
    for name, value, lo, hi in limits:
        if not lo <= value <= hi:
            return f"estimated {name} = {value:.4g} outside [{lo:.4g}, {hi:.4g}]"
    return None
