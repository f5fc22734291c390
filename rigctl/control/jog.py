"""A scripted servo command sequence behind the controllers' ``step()``: ``rigctl jog``.

:class:`SequencePlayer` plays the commands of a sequence (rigctl.identify.sequence, already
limited in amplitude and rate), one row a tick, so a jog runs through the runtime with
all of its safety: the arming handshake, the sensor checks, the safe values on a fault,
a stop or the sequence's end. No law acts on the commands. The SDRE observer (33)-(42)
runs on the measurements as with every controller, for the runtime's plausibility check
and for the telemetry (commissioning watches α̂_P and the disturbances it reconstructs).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from rigctl.control.controller import ControlOutput, initial_estimate
from rigctl.control.observer import SdreObserver
from rigctl.control.sdc import f_c
from rigctl.names import ALPHA_M, DP

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


class SequencePlayer:
    """``commands[k]`` = (u_P, u_M) [V] at tick k; after the last row, the last is held."""

    def __init__(
        self,
        model: RigParams,
        weights: ControllerParams,
        t_s_s: float,
        commands: np.ndarray,
        alpha_m0: float,
    ) -> None:
        commands = np.asarray(commands, dtype=float)
        if commands.ndim != 2 or commands.shape[1] != 2 or not len(commands):
            raise ValueError(
                f"commands: expected (ticks, 2) rows of u_P, u_M; got {commands.shape}"
            )
        if not np.isfinite(commands).all():
            raise ValueError("commands: not all finite")
        self._p = model
        self._commands = commands
        self._k = 0
        self.observer = SdreObserver(model, weights, t_s_s, initial_estimate(alpha_m0))

    @property
    def cold_solves(self) -> int:
        """The observer's Riccati solves (41) that refused their warm start."""
        return self.observer.riccati.cold_solves

    def step(
        self,
        dp_pa: float,
        omega_m_rad_per_s: float,
        omega_p_rad_per_s: float,
        torque_ref_nm: float,
        alpha_m_ref: float,
    ) -> ControlOutput:
        """The sequence's commands of this tick, clipped to the servo inputs' ranges; the
        references are not used (a jog follows no torque)."""
        p = self._p
        u_p, u_m = self._commands[min(self._k, len(self._commands) - 1)]
        self._k += 1
        u_p = min(max(float(u_p), -p.u_p_limit_v), p.u_p_limit_v)
        u_m = min(max(float(u_m), -p.u_m_limit_v), p.u_m_limit_v)
        x = self.observer.x_hat
        corrected = self.observer.correct((dp_pa, omega_m_rad_per_s), omega_p_rad_per_s)
        # the model's bent-axis servo (7) has no stops; the motor's holds it in [ε_M, 1]: a
        # u_M beyond them (a jog to the minimum stop at 0 V) moves the angle only to the stop
        u_m_held = min(max(u_m, p.eps_m / p.k_m_per_v), 1.0 / p.k_m_per_v)
        a_err = self.observer.predict(u_p, u_m_held)
        return ControlOutput(
            u_p_v=u_p,
            u_m_v=u_m,
            u_fb_v=0.0,
            u_dc_v=0.0,
            x_hat=x,
            torque_est_nm=f_c(float(x[ALPHA_M]), p) * float(x[DP]),  # y of eq. (15)
            w_nm_s=0.0,
            k_w=np.zeros(3),
            k_v=(0.0, 0.0),
            h=corrected.h,
            a_closed_loop=np.zeros((3, 3)),  # no loop is closed
            a_observer_error=a_err,
            tau_ref_shaped_nm=torque_ref_nm,
            u_m_wanted_v=u_m,
        )
