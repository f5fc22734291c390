"""The controllers a run may use, by name: the full structure of Fig. 6 and its baselines.

Every one has HstController's ``step(dp_pa, omega_m_rad_per_s, omega_p_rad_per_s,
torque_ref_nm, alpha_m_ref) -> ControlOutput`` and is built from the same arguments, so the
simulation, the runtime over the bus (with its safety checks) and the telemetry take any.

| name | law | state it uses |
|---|---|---|
| ``full`` | feedforward (13) + SDRE PI (25) + compensation (31) | SDRE observer (33)-(42) |
| ``sdre_pi`` | the same without the compensation (31) | the observer's α̂_P, Δp̂ (and α̂_M) |
| ``lqr_pi`` | eq. (25) with one gain designed at a nominal point (lqr_pi.py) | as sdre_pi |
| ``gs_pi`` | gain-scheduled PI on the torque error (gain_scheduled_pi.py) | none: measured |

``gs_pi`` computes the torque from the measured Δp and the angle α_M,d(k-1) that the
feedforward set, and schedules on that angle and the measured ω_P.

Each uses the feedforward (13) for the motor angle. The observer runs with every one of
them: for ``gs_pi`` only for the runtime's plausibility check and the telemetry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rigctl.control.controller import ControlOutput, HstController

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams, Scenario

DEFAULT_CONTROLLER = "full"


class Controller(Protocol):
    """What the loop needs of a controller: one step per tick, and the count of its
    Riccati solves that refused their warm start (for the run's statistics)."""

    @property
    def cold_solves(self) -> int: ...

    def step(
        self,
        dp_pa: float,
        omega_m_rad_per_s: float,
        omega_p_rad_per_s: float,
        torque_ref_nm: float,
        alpha_m_ref: float,
    ) -> ControlOutput: ...


Factory = Callable[["RigParams", "ControllerParams", float, float, "np.ndarray | None"], Controller]


def _full(model, weights, t_s_s, alpha_m_ref0, x_hat0):
    return HstController(model, weights, t_s_s, alpha_m_ref0, x_hat0)


def _sdre_pi(model, weights, t_s_s, alpha_m_ref0, x_hat0):
    return HstController(model, weights, t_s_s, alpha_m_ref0, x_hat0, compensation=False)


def _lqr_pi(model, weights, t_s_s, alpha_m_ref0, x_hat0):
    from rigctl.control.lqr_pi import FixedGainFeedback

    feedback = FixedGainFeedback(model, weights, t_s_s)
    return HstController(model, weights, t_s_s, alpha_m_ref0, x_hat0, compensation=False,
                         feedback=feedback)  # fmt: skip


def _gs_pi(model, weights, t_s_s, alpha_m_ref0, x_hat0):
    from rigctl.control.gain_scheduled_pi import GainScheduledPi

    return GainScheduledPi(model, weights, t_s_s, alpha_m_ref0, x_hat0)


CONTROLLERS: dict[str, tuple[Factory, str]] = {
    "full": (_full, "feedforward + SDRE PI + disturbance compensation + SDRE observer"),
    "sdre_pi": (_sdre_pi, "SDRE PI without the disturbance compensation"),
    "lqr_pi": (_lqr_pi, "fixed-gain LQR-PI designed at the envelope's middle"),
    "gs_pi": (_gs_pi, "gain-scheduled PI on the torque error"),
}


def unknown_controller(name: object) -> str | None:
    """Why ``name`` names no controller (None if it does)."""
    if isinstance(name, str) and name in CONTROLLERS:
        return None
    return f"unknown controller {name!r} (one of {', '.join(CONTROLLERS)})"


def choose(sc: Scenario, name: str | None, problems: list[str]) -> Scenario:
    """The scenario with the controller it runs: ``name`` (the --controller option) if
    given, else its ``[controller] name``; a problem naming the option or file:key if that
    names no controller here."""
    chosen = sc.controller_name if name is None else name
    problem = unknown_controller(chosen)
    if problem is not None:
        problems.append(f"{sc.source}:controller.name: {problem}" if name is None
                        else f"--controller: {problem}")  # fmt: skip
    return dataclasses.replace(sc, controller_name=chosen)


def make_controller(
    name: str,
    model: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    alpha_m_ref0: float,
    x_hat0: np.ndarray | None = None,
) -> Controller:
    """The controller ``name`` of CONTROLLERS; ValueError for an unknown name."""
    problem = unknown_controller(name)
    if problem is not None:
        raise ValueError(problem)
    return CONTROLLERS[name][0](model, weights, t_s_s, alpha_m_ref0, x_hat0)
