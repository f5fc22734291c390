"""The control structure of Fig. 6 as one step per tick: measurements and references in,
servo commands and the internals out. No block reads the plant's truth.

Order within tick k, all from the observer's estimate x̂(k|k), its prediction x̂(k) of
eq. (39) corrected by this tick's measurement (a departure; observer.py says why):
feedforward (13) -> torque reference generator (reference.py) -> SDRE PI feedback (24)-(25)
about its reference state -> compensation (31), led by the motor flow the shaped torque
will draw -> u_P (32), then the integrator (17) with its anti-windup (conditional
integration) and the observer's prediction (39) with this tick's command.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control import _feedback
from rigctl.control.disturbance import DisturbanceCompensator, lumped_disturbance
from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.observer import SdreObserver
from rigctl.control.reference import (
    ReferenceState,
    TorqueReferenceGenerator,
    motor_flow_change,
    rate_limits,
    reference_state,
)
from rigctl.control.sdc import f_c, f_pump
from rigctl.control.sdre_pi import SdrePiFeedback
from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M, Q_U, X_HAT_SIZE

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


class ControlOutput(NamedTuple):
    """One tick's commands and the internals behind them (a NamedTuple: built every tick,
    it costs a fifth of a frozen dataclass's 2.4 µs)."""

    u_p_v: float  # eq. (32), clipped to the servo input range
    u_m_v: float  # eq. (13), clipped likewise
    u_fb_v: float  # eq. (25), with the reference feedforward (reference.py)
    u_dc_v: float  # eq. (31)
    x_hat: np.ndarray  # x̂(k) of eq. (39), the prediction (layout: rigctl.names)
    torque_est_nm: float  # f_c(α̂_M) Δp̂ of x̂(k|k), the output y of eq. (15) the laws used
    w_nm_s: float  # the integral state of eq. (17) used in this tick's law
    k_w: np.ndarray  # eq. (24)
    k_v: tuple[float, float]  # (k_V1, k_V0) of eq. (31)
    h: np.ndarray  # observer gain of eq. (42)
    a_closed_loop: np.ndarray  # A_wd - b_wd k_w' (3, 3), for eq. (26) and Fig. 4
    a_observer_error: np.ndarray  # A_ed - H C_m (6, 6), for Fig. 5
    tau_ref_shaped_nm: float = math.nan  # τ_s of the reference generator (r without it)
    integrated: bool = True  # False: the anti-windup held the integral this tick
    u_m_wanted_v: float = math.nan  # eq. (13) before the clip


def initial_estimate(alpha_m_ref0: float) -> np.ndarray:
    """The rig at rest: swashplate neutral, motor at its commanded angle, no disturbance."""
    x = np.zeros(X_HAT_SIZE)
    x[ALPHA_M] = alpha_m_ref0
    return x


class HstController:
    def __init__(
        self,
        model: RigParams,
        weights: ControllerParams,
        t_s_s: float,
        alpha_m_ref0: float,
        x_hat0: np.ndarray | None = None,
        *,
        compensation: bool = True,
        feedback: SdrePiFeedback | None = None,
    ) -> None:
        """``compensation`` False drops eq. (31) and its lead (k_V = 0); ``feedback`` another
        gain law for eq. (25) (rigctl/control/lqr_pi.py); both for the baselines."""
        self._p = model
        self._t_s = t_s_s
        self._reference_state = weights.reference_state_feedforward
        self._weights = weights
        self.feedforward = BentAxisFeedforward(model, t_s_s, alpha_m_ref0)
        self.feedback = SdrePiFeedback(weights, t_s_s) if feedback is None else feedback
        self.compensation = compensation
        self._design_params = _feedback.pack(model)
        self.compensator = DisturbanceCompensator()
        x0 = initial_estimate(alpha_m_ref0) if x_hat0 is None else x_hat0
        self.observer = SdreObserver(model, weights, t_s_s, x0)
        # starts from the estimated torque: at rest 0, at a re-arm what the rig holds
        self.generator = (
            TorqueReferenceGenerator(weights, t_s_s, f_c(x0[ALPHA_M], model) * x0[DP])
            if weights.reference_state_feedforward and weights.reference_generator
            else None
        )

    @property
    def cold_solves(self) -> int:
        """The ticks whose Riccati equation (23) or (41) refused its warm start and was
        solved cold instead (rigctl.control.dare.DareTracker), so far."""
        return self.feedback.riccati.cold_solves + self.observer.riccati.cold_solves

    def step(
        self,
        dp_pa: float,
        omega_m_rad_per_s: float,
        omega_p_rad_per_s: float,
        torque_ref_nm: float,
        alpha_m_ref: float,
    ) -> ControlOutput:
        """Tick k of Fig. 6 on x̂(k|k), the prediction x̂(k) corrected by this tick's
        measurement: the commands, then the integral (17) and the observer's prediction (39)
        with this tick's command.

        Parameters
        ----------
        dp_pa : float
            Measured Δp(k) [Pa].
        omega_m_rad_per_s : float
            Measured ω_M(k) [rad/s].
        omega_p_rad_per_s : float
            Measured pump speed ω_P(k) [rad/s], a known input.
        torque_ref_nm : float
            The torque reference r(k) [N·m].
        alpha_m_ref : float
            The bent-axis reference α_M,d(k) (normalised, ε_M to 1).

        Returns
        -------
        ControlOutput
            u_P and u_M [V], clipped to the servo inputs, and the internals; its
            ``x_hat`` is the prediction x̂(k) (layout: rigctl.names); the laws used it
            corrected, x̂(k|k), whose torque is ``torque_est_nm``.

        Raises
        ------
        DareError
            A Riccati equation (23) or (41) the solver cannot solve.
        numpy.linalg.LinAlgError, ArithmeticError, ValueError
            From the linear algebra on inputs it cannot use.

        Notes
        -----
        Changes the controller by one tick: x̂ becomes x̂(k+1), and the integral w, the
        compensator's v(k-1), the feedforward's α_M,d(k-1) and the reference generator
        advance. No I/O, no clock: the same inputs give the same numbers.
        """
        p = self._p
        x_pred = self.observer.x_hat
        corrected = self.observer.correct((dp_pa, omega_m_rad_per_s), omega_p_rad_per_s)
        x = corrected.x_hat.tolist()  # the scalar laws below run on plain floats
        alpha_p, alpha_m, dp, omega_m, q_u = x[ALPHA_P], x[ALPHA_M], x[DP], x[OMEGA_M], x[Q_U]

        u_m = self.feedforward.step(alpha_m_ref)
        torque_per_pa, f = f_c(alpha_m, p), f_pump(alpha_p, omega_p_rad_per_s, p)
        # the design model (15)-(21), the gain (24), (k_V1, k_V0) of (31) and A_wd - b_wd k_w'
        k_w, k_v1, k_v0, a_cl = self.feedback.kernel.tick_one(f, torque_per_pa,
                                                              self._design_params,
                                                              self.compensation)  # fmt: skip
        k = k_w.tolist()
        w = self.feedback.w_nm_s
        v = lumped_disturbance(alpha_m, omega_m, q_u, p)
        tau_ref, ref = self._reference(torque_ref_nm, torque_per_pa, f, v, omega_p_rad_per_s)
        u_fb = self.feedback.control(k, alpha_p, dp, ref.dp_pa, ref.alpha_p, ref.u_v)
        u_dc = self.compensator.step(v, k_v1, k_v0)

        if self.generator is not None:  # eq. (31) lags v by 1.5 ticks: see motor_flow_change
            u_fb += (k_v1 + k_v0) * motor_flow_change(tau_ref, torque_per_pa, x, self._t_s, p)
        u_p_wanted = u_fb + u_dc
        u_p = min(max(u_p_wanted, -p.u_p_limit_v), p.u_p_limit_v)
        u_m_wanted = u_m
        u_m = min(max(u_m, -p.u_m_limit_v), p.u_m_limit_v)

        torque = torque_per_pa * dp
        saturation = int(u_p_wanted > p.u_p_limit_v) - int(u_p_wanted < -p.u_p_limit_v)
        integrated = self.feedback.integrate(tau_ref, torque, saturation, k[2])
        a_err = self.observer.predict(u_p, u_m)
        return ControlOutput(
            u_p_v=u_p,
            u_m_v=u_m,
            u_fb_v=u_fb,
            u_dc_v=u_dc,
            x_hat=x_pred,
            torque_est_nm=torque,
            w_nm_s=w,
            k_w=k_w,
            k_v=(k_v1, k_v0),
            h=corrected.h,
            a_closed_loop=a_cl,
            a_observer_error=a_err,
            tau_ref_shaped_nm=tau_ref,
            integrated=integrated,
            u_m_wanted_v=u_m_wanted,
        )

    def _reference(
        self, torque_ref_nm: float, torque_per_pa: float, f: float, v: float, omega_p: float
    ) -> tuple[float, ReferenceState]:
        """The torque the integral tracks and the reference state of the law (25):
        r and [0, r/f_c] or [0, 0] without the generator, else τ_s and its x_r, u_r;
        at the estimate's f_c(α̂_M), f(α̂_P) of eq. (16) and lumped disturbance v."""
        p = self._p
        if self.generator is None:
            dp_ref = torque_ref_nm / torque_per_pa if self._reference_state else 0.0
            return torque_ref_nm, ReferenceState(0.0, dp_ref, 0.0)
        limits = rate_limits(torque_per_pa, f, omega_p, v, p, self._weights)
        shaped = self.generator.step(torque_ref_nm, limits)
        return shaped.tau_nm, reference_state(shaped, torque_per_pa, f, self._t_s, p)
