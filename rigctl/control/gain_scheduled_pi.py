"""Gain-scheduled PI control of the motor torque: the state of practice the paper names.

Law (velocity form, which is bumpless when the gains move and winds up nowhere):

    e(k) = τ_M,d(k) - f_c(α_M,d(k-1)) Δp_meas(k),
    u_P(k) = sat(u_P(k-1) + K_P (e(k) - e(k-1)) + K_I T_s e(k)),

i.e. C(z) = K_P + K_I T_s z/(z - 1) on the torque error. The integral is u_P(k-1) itself,
taken after the clip: a tick at the limit adds nothing beyond it (the velocity form's
anti-windup). The torque is computed from measured Δp and the bent-axis angle that the
feedforward (13) has set, α_M(k) = α_M,d(k-1); the law uses no state estimate. The motor
angle is commanded by the feedforward (13), as in the full structure.

Schedule: K_P, K_I on a grid over α_M in [ε_M, 1] and ω_P over the envelope, bilinear in
between (clamped at the edges), scheduled on α_M,d(k-1) and the measured ω_P. At each grid
point the plant is linearised at the steady state that holds ``trim_torque_nm`` (eq. 9 +
the disturbance models of eq. 43 as the design model knows them):

    x = [α_P, Δp, ω_M],  dα_P/dt = (k_P u_P - α_P)/T_uP,
    C_H dΔp/dt = F α_P - 2 f_c ω_M - λ Δp,   F = 2 V_P ω_P α_Pmax / cos²(α_Pmax α_P0),
    (1 + r_J) J_V dω_M/dt = f_c Δp - (d_V + τ_f'(ω_M0)) ω_M,   y = τ_M = f_c Δp,

sampled with a zero-order hold at T_s (no further delay: the sample and the command share
a tick). Tuning ([gain_scheduled_pi] of the controller file), per grid point: a phase
margin from ``phase_margins_deg`` at the highest crossover frequency for which K_P ≥ 0,
K_I > 0, the sampled loop is stable and the peak sensitivity max|1/(1 + C G)| stays
≤ ``max_sensitivity`` (which also bounds the gain margin to ≥ Ms/(Ms - 1)). Given the
crossover θ_c = ω_c T_s the margin fixes C(e^{jθ_c}) = e^{j(φ_m - π)}/G(e^{jθ_c}), two
real equations for K_P and K_I:

    K_I = -2 Im C / (T_s cot(θ_c/2)),   K_P = Re C - K_I T_s / 2.

The SDRE observer (33)-(42) runs alongside on the same commands and samples, only for what
the runtime checks (the estimate's plausibility, the α̂_M it holds in the safe state) and
for the telemetry; it does not enter the law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control.controller import ControlOutput, initial_estimate
from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.observer import SdreObserver
from rigctl.control.sdc import f_c
from rigctl.control.sdre_pi import design_model
from rigctl.names import ALPHA_P

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


@dataclass(frozen=True)
class PiTuning:
    """The tuning rule of the module docstring ([gain_scheduled_pi] of the controller
    file: ControllerParams.gs_*)."""

    max_sensitivity: float  # Ms
    trim_torque_nm: float  # the steady state each grid point is linearised at
    grid_alpha_m: int
    grid_omega_p: int
    # the candidates (φ_m, ω_c): margins evenly in [lo, hi] degrees, crossovers log-spaced
    # from 0.01/T_s to 0.9 π/T_s rad/s
    phase_margins_deg: tuple[float, float]
    phase_margin_candidates: int
    crossover_candidates: int

    @classmethod
    def of(cls, weights: ControllerParams) -> PiTuning:
        w = weights
        return cls(w.gs_max_sensitivity, w.gs_trim_torque_nm, w.gs_grid_alpha_m,
                   w.gs_grid_omega_p, (w.gs_phase_margin_min_deg, w.gs_phase_margin_max_deg),
                   w.gs_phase_margin_candidates, w.gs_crossover_candidates)  # fmt: skip


class GainSchedule(NamedTuple):
    alpha_m: np.ndarray  # (n_a,) grid of α_M
    omega_p_rad_per_s: np.ndarray  # (n_w,) grid of ω_P
    k_p_v_per_nm: np.ndarray  # (n_a, n_w)
    k_i_v_per_nm_s: np.ndarray  # (n_a, n_w)
    crossover_rad_per_s: np.ndarray  # (n_a, n_w) the crossover chosen

    def gains(self, alpha_m: float, omega_p_rad_per_s: float) -> tuple[float, float]:
        """(K_P, K_I) bilinear between the grid points, clamped at the grid's edges."""
        i, s = _cell(self.alpha_m, alpha_m)
        j, t = _cell(self.omega_p_rad_per_s, omega_p_rad_per_s)

        def blend(g: np.ndarray) -> float:
            return float(
                (1 - s) * ((1 - t) * g[i, j] + t * g[i, j + 1])
                + s * ((1 - t) * g[i + 1, j] + t * g[i + 1, j + 1])
            )

        return blend(self.k_p_v_per_nm), blend(self.k_i_v_per_nm_s)


def _cell(grid: np.ndarray, x: float) -> tuple[int, float]:
    """The grid cell holding x (clamped) and x's position in it, in [0, 1]."""
    x = min(max(x, float(grid[0])), float(grid[-1]))
    i = min(int(np.searchsorted(grid, x, side="right")) - 1, len(grid) - 2)
    return i, (x - float(grid[i])) / float(grid[i + 1] - grid[i])


def linearised_plant(
    alpha_m: float, omega_p_rad_per_s: float, tau_nm: float, p: RigParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, b, c) of the module docstring's linearisation at the steady state holding τ."""
    fc = f_c(alpha_m, p)
    dp0 = tau_nm / fc
    # the speed at which the load takes the torque: f_c Δp = d_V ω + τ_f(ω), τ_f ≈ its
    # Coulomb level once the motor turns (the tanh's scale is 0.1 rad/s)
    omega_m0 = max(tau_nm - p.coulomb_nm, 0.0) / p.d_v_nm_s_per_rad if p.d_v_nm_s_per_rad else 0.0
    sech = 1.0 / math.cosh(min(omega_m0 / p.coulomb_omega_rad_per_s, 350.0))
    friction_slope = p.coulomb_nm / p.coulomb_omega_rad_per_s * sech**2
    flow = 2.0 * fc * omega_m0 + p.leak_m3_per_s_pa * dp0
    x0 = math.atan(flow / (2.0 * p.v_p_m3_per_rad * omega_p_rad_per_s))  # α_Pmax α_P0
    pump_gain = 2.0 * p.v_p_m3_per_rad * omega_p_rad_per_s * p.alpha_p_max_rad / math.cos(x0) ** 2
    inertia = (1.0 + p.tau_u_inertia_ratio) * p.j_v_kg_m2
    a = np.array(
        [
            [-1.0 / p.t_up_s, 0.0, 0.0],
            [pump_gain / p.c_h_m3_per_pa, -p.leak_m3_per_s_pa / p.c_h_m3_per_pa,
             -2.0 * fc / p.c_h_m3_per_pa],
            [0.0, fc / inertia, -(p.d_v_nm_s_per_rad + friction_slope) / inertia],
        ]
    )  # fmt: skip
    return a, np.array([p.k_p_per_v / p.t_up_s, 0.0, 0.0]), np.array([0.0, fc, 0.0])


def zoh(a: np.ndarray, b: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold sampling of dx/dt = A x + b u."""
    from scipy.linalg import expm

    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = a, b
    e = expm(m * t_s)
    return e[:n, :n], e[:n, n]


def _frequency_response(a_d: np.ndarray, b_d: np.ndarray, c: np.ndarray,
                        theta: np.ndarray) -> np.ndarray:  # fmt: skip
    """G(e^{jθ}) = c (e^{jθ} I - A_d)^-1 b_d for each θ."""
    z = np.exp(1j * theta)[:, None, None] * np.eye(len(b_d)) - a_d
    return np.linalg.solve(z, np.broadcast_to(b_d, (len(theta), len(b_d)))[..., None])[..., 0] @ c


def tune_pi(a_d: np.ndarray, b_d: np.ndarray, c: np.ndarray, t_s: float,
            tuning: PiTuning) -> tuple[float, float, float]:  # fmt: skip
    """(K_P, K_I, ω_c) by the rule of the module docstring for the sampled plant."""
    nyquist = math.pi / t_s
    omegas = np.geomspace(0.01 / t_s, 0.9 * nyquist, tuning.crossover_candidates)
    margins = np.radians(np.linspace(*tuning.phase_margins_deg, tuning.phase_margin_candidates))
    theta_c = omegas * t_s
    g_c = _frequency_response(a_d, b_d, c, theta_c)
    # every (φ_m, ω_c) candidate: C(e^{jθ_c}) = e^{j(φ_m - π)} / G(e^{jθ_c})
    c_wanted = np.exp(1j * (margins[:, None] - math.pi)) / g_c[None, :]
    k_i = (-2.0 * c_wanted.imag / (t_s / np.tan(theta_c / 2.0))).ravel()
    k_p = (c_wanted.real - k_i.reshape(c_wanted.shape) * t_s / 2.0).ravel()
    w_c = np.broadcast_to(omegas, c_wanted.shape).ravel()
    theta = np.geomspace(1e-4, math.pi, 400)
    g = _frequency_response(a_d, b_d, c, theta)
    integ = np.exp(1j * theta) / (np.exp(1j * theta) - 1.0)  # z/(z - 1)
    ok = (k_p >= 0.0) & (k_i > 0.0)
    loop = (k_p[ok, None] + k_i[ok, None] * t_s * integ[None, :]) * g[None, :]
    ms = np.abs(1.0 / (1.0 + loop)).max(axis=1)
    candidates = np.flatnonzero(ok)[ms <= tuning.max_sensitivity]
    n = len(b_d)
    for idx in candidates[np.argsort(-k_i[candidates])]:
        kp, ki = float(k_p[idx]), float(k_i[idx])
        # the sampled loop with the PI's sum s(k) = Σ_{j<k} e(j), r = 0: e = -c x,
        # u = K_P e + K_I T_s (s + e)
        closed = np.zeros((n + 1, n + 1))
        closed[:n, :n] = a_d - (kp + ki * t_s) * np.outer(b_d, c)
        closed[:n, n] = ki * t_s * b_d
        closed[n, :n] = -c
        closed[n, n] = 1.0
        if np.abs(np.linalg.eigvals(closed)).max() < 1.0:
            return kp, ki, float(w_c[idx])
    raise ValueError(
        f"no PI gains with a peak sensitivity ≤ {tuning.max_sensitivity:g} stabilise the "
        "linearised plant"
    )


@cache
def gain_schedule(p: RigParams, t_s_s: float, tuning: PiTuning) -> GainSchedule:
    """K_P, K_I tuned at every grid point of the module docstring (cached per model)."""
    alpha_m = np.linspace(p.eps_m, 1.0, tuning.grid_alpha_m)
    omega_p = np.linspace(p.omega_p_min_rad_per_s, p.omega_p_max_rad_per_s, tuning.grid_omega_p)
    shape = (len(alpha_m), len(omega_p))
    k_p, k_i, w_c = np.empty(shape), np.empty(shape), np.empty(shape)
    for i, a_m in enumerate(alpha_m):
        for j, w_p in enumerate(omega_p):
            a, b, c = linearised_plant(float(a_m), float(w_p), tuning.trim_torque_nm, p)
            a_d, b_d = zoh(a, b, t_s_s)
            k_p[i, j], k_i[i, j], w_c[i, j] = tune_pi(a_d, b_d, c, t_s_s, tuning)
    for arr in (alpha_m, omega_p, k_p, k_i, w_c):
        arr.setflags(write=False)
    return GainSchedule(alpha_m, omega_p, k_p, k_i, w_c)


class GainScheduledPi:
    """The law of the module docstring, with the step() of HstController."""

    def __init__(
        self,
        model: RigParams,
        weights: ControllerParams,
        t_s_s: float,
        alpha_m_ref0: float,
        x_hat0: np.ndarray | None = None,
    ) -> None:
        self._p = model
        self._t_s = t_s_s
        self.schedule = gain_schedule(model, t_s_s, PiTuning.of(weights))
        self.feedforward = BentAxisFeedforward(model, t_s_s, alpha_m_ref0)
        x0 = initial_estimate(alpha_m_ref0) if x_hat0 is None else x_hat0
        self.observer = SdreObserver(model, weights, t_s_s, x0)  # monitoring only
        self._alpha_m = float(alpha_m_ref0)  # α_M,d(k-1): the angle the motor holds now
        self._u_p_v = 0.0  # u_P(k-1) after its clip: the integral of the velocity form
        self._e_prev_nm: float | None = None

    @property
    def cold_solves(self) -> int:
        """The observer's Riccati solves (41) that refused their warm start (HstController's)."""
        return self.observer.riccati.cold_solves

    def step(
        self,
        dp_pa: float,
        omega_m_rad_per_s: float,
        omega_p_rad_per_s: float,
        torque_ref_nm: float,
        alpha_m_ref: float,
    ) -> ControlOutput:
        p, t_s = self._p, self._t_s
        x = self.observer.x_hat
        u_m_wanted = self.feedforward.step(alpha_m_ref)
        alpha_m, self._alpha_m = self._alpha_m, alpha_m_ref
        torque_per_pa = f_c(alpha_m, p)
        torque = torque_per_pa * dp_pa
        e = torque_ref_nm - torque
        k_p, k_i = self.schedule.gains(alpha_m, omega_p_rad_per_s)
        de = 0.0 if self._e_prev_nm is None else e - self._e_prev_nm
        u_p_wanted = self._u_p_v + k_p * de + k_i * t_s * e
        u_p = min(max(u_p_wanted, -p.u_p_limit_v), p.u_p_limit_v)
        u_m = min(max(u_m_wanted, -p.u_m_limit_v), p.u_m_limit_v)
        self._u_p_v, self._e_prev_nm = u_p, e
        corrected = self.observer.correct((dp_pa, omega_m_rad_per_s), omega_p_rad_per_s)
        a_err = self.observer.predict(u_p, u_m)
        # the PI as the state feedback u = -k_w' [α_P, Δp, w] of eq. (25) with
        # w = (u_P - K_P e)/K_I, for the design-model closed loop of eq. (26)
        k_w = np.array([0.0, k_p * torque_per_pa, -k_i])
        m = design_model(float(x[ALPHA_P]), alpha_m, omega_p_rad_per_s, t_s, p)
        return ControlOutput(
            u_p_v=u_p,
            u_m_v=u_m,
            u_fb_v=u_p_wanted,
            u_dc_v=0.0,
            x_hat=x,
            torque_est_nm=torque,
            w_nm_s=(u_p - k_p * e) / k_i,
            k_w=k_w,
            k_v=(0.0, 0.0),
            h=corrected.h,
            a_closed_loop=m.a_wd - m.b_wd[:, None] * k_w,
            a_observer_error=a_err,
            tau_ref_shaped_nm=torque_ref_nm,
            integrated=u_p == u_p_wanted,
            u_m_wanted_v=u_m_wanted,
        )
