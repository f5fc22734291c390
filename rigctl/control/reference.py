"""Torque reference generator and the reference state it implies (not in the paper).

Why a generator, not a linear prefilter. A torque step asks for an infinite rate of Δp;
fed to the reference state feedforward of eq. (25) it jumps u_FB, and the integral (17)
fills while the loop catches up: 31-35 % overshoot. A linear two-degree-of-freedom
prefilter would tame steps but lag every ramp by its time constant. The generator here
passes a reference the rig can follow unchanged and reshapes only what it cannot: the
shaped torque τ_s has a bounded rate (the pump's flow left over by the motor) and a bounded
second derivative (the swashplate's rate), and approaches a new level without overshoot.
Its derivatives then give the reference state [α_P,r, Δp_r] and input u_r that make the
design model follow τ_s exactly, so the feedback (25) and the integral only trim.

Limits, from the design model (15) at the current estimate, with the compensation (31)
cancelling the lumped disturbance v of eq. (14) (v = -(motor flow) - q_U, in m³/s):

    C_H dΔp/dt = q_P(α_P) + v,            q_P(α) = 2 V_P tan(α_Pmax α) ω_P,
    τ = f_c(α_M) Δp                  =>   dτ/dt = f_c/C_H (q_P(α_P) + v),

so with a share m of the swashplate range kept for the feedback (α_P within ±(1 - m)),

    rate_hi = f_c/C_H (q_P(1 - m) + v) ≥ 0,   rate_lo = f_c/C_H (q_P(-(1 - m)) + v) ≤ 0,

(clamped at 0: the generator limits rates, it never pulls the level back; a level the pump
cannot hold saturates u_P, which the integral's anti-windup handles). With f = f_pump of
eq. (16) (dΔp/dt per unit α_P), d²τ/dt² = f_c f dα_P/dt, and the swashplate rate the
shaped reference may ask for, ρ [1/s], bounds it: |d²τ_s/dt²| ≤ a_max = f_c f ρ.

Tracking law, per tick (T_s). The state (τ_s, dτ_s/dt) is a double integrator whose second
derivative a is held over the tick (τ_s gains T_s dτ_s/dt + T_s² a/2). Locked on a
followable reference it is that reference: τ_s = r, dτ_s/dt = ṙ, a = r̈. After a step it
chases r with e = τ_s - r by a linear law with a double pole at z = exp(-T_s/T_r),

    a = r̈ - k_1 e - k_2 (dτ_s/dt - ṙ),   k_1 = (1 - z)²/T_s²,   k_2 = (1 - z)(3 + z)/(2 T_s),

which from rest reaches a new level monotonically, e(k) = e(0) (1 + c k) z^k with c > 0.
Two bounds keep that true at the limits: the rate toward r after the tick is at most
sqrt(2 D |e|) with D = a_max/2 (a stop at half the bound) and at most what reaches r
within the tick (2|e|/T_s less the present rate toward it); then dτ_s/dt is clipped to
[rate_lo, rate_hi] and a to ±a_max. It locks again within lock_nm = T_s³ j_max/10 of r.

The rates ṙ, r̈ of the given reference are backward differences over the last four ticks
(exact for a cubic; ṙ at k, r̈ clipped to ±a_max). Where ṙ leaves [rate_lo, rate_hi], or
the third difference exceeds T_s³ j_max (a jerk no smooth reference has: a step of more
than T_s³ j_max, seen for the three ticks whose differences it spoils), the reference is
not followable: the lock is lost, the chase starts at rest where τ_s was, and a step is a
change of level only. It is followable again once three ticks in a row pass both tests:
then no window of four references holds a jump the tests refused, whose differences would
give the chase rates the reference does not have (a 0.5 N·m step against a 12 N·m/s rate
bound passed the third tick after it with ṙ = 3 N·m/s, r̈ = 200 N·m/s², and overshot by
0.16 N·m). A smaller jump that passes throughout is passed as given.

Reference state (the design model driven along τ_s, α_M held over the tick):

    Δp_r = τ_s / f_c,   α_P,r = (dτ_s/dt) / (f_c f),   dα_P,r/dt = (d²τ_s/dt²) / (f_c f),
    u_r = (α_P,r + T_s/(1 - a) dα_P,r/dt) / k_P,   a = exp(-T_s/T_uP),

u_r being the held input of the exact zero-order-hold servo lag (7) that moves α_P from
α_P,r by T_s dα_P,r/dt in one tick (Euler's T_uP would overstate the servo gain by 27 %).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

from rigctl.control.sdc import FLOATS, MathOps
from rigctl.names import OMEGA_M, TAU_U

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams


# the ticks whose windows of four references hold any one of them beside a newer one
STENCIL_TICKS = 3


class RateLimits(NamedTuple):
    """What the rig can follow at this tick, in torque units."""

    rate_lo_nm_per_s: float  # ≤ 0
    rate_hi_nm_per_s: float  # ≥ 0
    accel_max_nm_per_s2: float  # > 0


class ShapedReference(NamedTuple):
    tau_nm: float  # τ_s(k)
    rate_nm_per_s: float  # dτ_s/dt(k)
    accel_nm_per_s2: float  # d²τ_s/dt², held over [k, k+1)


class ReferenceState(NamedTuple):
    alpha_p: float  # α_P,r
    dp_pa: float  # Δp_r
    u_v: float  # u_r


def rate_limits(
    f_c_m3_per_rad: float,
    f_pump_pa_per_s: float,
    omega_p_rad_per_s: float,
    v_m3_per_s: float,
    p: RigParams,
    weights: ControllerParams,
    ops: MathOps = FLOATS,
) -> RateLimits:
    """The limits of the module docstring at the operating point (f_c, f, ω_P, v).

    For any sign of the estimates: an observer far off its rig (or a reversed pump) can
    give α̂_M < 0 or ω_P < 0, which turns the flow range into the torque range reversed;
    the bounds are then the ends of that range, and the acceleration bound a magnitude.
    """
    reach = 1.0 - weights.ref_alpha_p_margin
    q_top = 2.0 * p.v_p_m3_per_rad * ops.tan(p.alpha_p_max_rad * reach) * omega_p_rad_per_s
    per_flow = f_c_m3_per_rad / p.c_h_m3_per_pa
    end0, end1 = per_flow * (-q_top + v_m3_per_s), per_flow * (q_top + v_m3_per_s)
    return RateLimits(
        ops.min(ops.min(0.0, end0), end1),
        ops.max(ops.max(0.0, end0), end1),
        abs(f_c_m3_per_rad * f_pump_pa_per_s) * weights.ref_alpha_p_rate_per_s,
    )


class TorqueReferenceGenerator:
    """The tracking law of the module docstring; its state is (τ_s, dτ_s/dt) and the last
    two given references."""

    def __init__(self, weights: ControllerParams, t_s_s: float, tau0_nm: float) -> None:
        self._t_s = t_s_s
        # the linear law's double pole at z = exp(-T_s/T_r), for the ZOH double integrator
        pole = math.exp(-t_s_s / weights.ref_time_constant_s)
        self._k1 = (1.0 - pole) ** 2 / t_s_s**2
        self._k2 = (1.0 - pole) * (3.0 + pole) / (2.0 * t_s_s)
        self._tau = tau0_nm
        self._rate = 0.0
        self._accel = 0.0
        self._jump_nm = weights.ref_jerk_max_nm_per_s3 * t_s_s**3
        self._lock_nm = 0.1 * self._jump_nm
        self._r_hist: tuple[float, float, float] | None = None  # r(k-1), r(k-2), r(k-3)
        self._passed = STENCIL_TICKS  # ticks in a row whose window passed the tests
        self.locked = False

    def step(self, r_nm: float, limits: RateLimits) -> ShapedReference:
        t_s = self._t_s
        r_rate, r_accel, followable = self._reference_rates(r_nm, limits)
        if self.locked and not followable:
            # the rates passed while locked came from differences a jump may have spoiled:
            # the chase starts at rest where the last tick left the shaped torque
            self._rate = self._accel = 0.0
        # advance the state over the last tick with its held second derivative
        tau = self._tau + t_s * self._rate + 0.5 * t_s * t_s * self._accel
        rate = self._rate + t_s * self._accel
        e = tau - r_nm
        # locked: on a followable reference, which is passed as given with its rates; a
        # step unlocks, and the chase locks again once within lock_nm of the new level
        self.locked = followable and (self.locked or abs(e) <= self._lock_nm)
        if self.locked:
            self._tau, self._rate, self._accel = r_nm, r_rate, r_accel
            return ShapedReference(r_nm, r_rate, r_accel)
        a_max = limits.accel_max_nm_per_s2
        # the linear law, critically damped: a double pole at exp(-T_s/T_r)
        accel = r_accel - self._k1 * e - self._k2 * (rate - r_rate)
        next_rate = rate + t_s * accel
        # braking: the rate toward r after this tick no more than a stop at D = a_max/2
        # allows, sqrt(2 D |e|), nor more than reaches r within the tick (the mean of the
        # two rates times T_s is at most |e|)
        toward = -1.0 if e > 0.0 else 1.0
        closing_now = toward * (rate - r_rate)
        cap = max(0.0, min(2.0 * abs(e) / t_s - closing_now, math.sqrt(a_max * abs(e))))
        closing = toward * (next_rate - r_rate)
        if closing > cap:
            next_rate = r_rate - math.copysign(cap, e)
        next_rate = min(max(next_rate, limits.rate_lo_nm_per_s), limits.rate_hi_nm_per_s)
        accel = min(max((next_rate - rate) / t_s, -a_max), a_max)
        self._tau, self._rate, self._accel = tau, rate, accel
        return ShapedReference(tau, rate, accel)

    def _reference_rates(self, r_nm: float, limits: RateLimits) -> tuple[float, float, bool]:
        """ṙ, r̈ by three-tick backward differences, and whether r is followable (if not,
        the rates are zero)."""
        rate, accel, jump, self._r_hist = stencil(r_nm, self._r_hist, self._t_s)
        passed = (
            abs(jump) <= self._jump_nm
            and limits.rate_lo_nm_per_s <= rate <= limits.rate_hi_nm_per_s
        )
        self._passed = self._passed + 1 if passed else 0
        if self._passed < STENCIL_TICKS:
            return 0.0, 0.0, False
        a_max = limits.accel_max_nm_per_s2
        return rate, min(max(accel, -a_max), a_max), True


def stencil(
    r_nm: float, hist: tuple[float, float, float] | None, t_s_s: float
) -> tuple[float, float, float, tuple[float, float, float]]:
    """ṙ(k), r̈ and the third difference of the references r(k), r(k-1), r(k-2), r(k-3)
    (``hist`` holds the last three; None: r was held before), and the history for k+1."""
    r1, r2, r3 = (r_nm, r_nm, r_nm) if hist is None else hist
    # the cubic through the last four references: its rate at k, its second
    # derivative at k + 1/2 (the middle of the tick the held value acts over)
    rate = (11.0 * r_nm - 18.0 * r1 + 9.0 * r2 - 2.0 * r3) / (6.0 * t_s_s)
    accel = (2.0 * r_nm - 5.0 * r1 + 4.0 * r2 - r3) / (t_s_s * t_s_s)
    return rate, accel, r_nm - 3.0 * r1 + 3.0 * r2 - r3, (r_nm, r1, r2)


def reference_state(
    shaped: ShapedReference,
    f_c_m3_per_rad: float,
    f_pump_pa_per_s: float,
    t_s_s: float,
    p: RigParams,
    ops: MathOps = FLOATS,
) -> ReferenceState:
    """[α_P,r, Δp_r] and u_r of the module docstring."""
    per_alpha = f_c_m3_per_rad * f_pump_pa_per_s  # dτ/dt per unit α_P
    alpha_p = shaped.rate_nm_per_s / per_alpha
    alpha_p_rate = shaped.accel_nm_per_s2 / per_alpha
    lag = ops.exp(-t_s_s / p.t_up_s)
    u = (alpha_p + t_s_s / (1.0 - lag) * alpha_p_rate) / p.k_p_per_v
    return ReferenceState(alpha_p, shaped.tau_nm / f_c_m3_per_rad, u)


def motor_flow_change(
    tau_s_nm: float, f_c_m3_per_rad: float, x_hat: Sequence[float], t_s_s: float, p: RigParams
) -> float:
    """Δv, how far the lumped disturbance v of eq. (14) moves over the 1.5 ticks by which
    the compensation (31) lags it, because the shaped torque accelerates the motor (m³/s):

        Δv = -2 f_c (1.5 T_s) dω_M/dt,   J_V dω_M/dt = τ_s - d_V ω̂_M - τ̂_U   (eq. 9, row 4).

    The compensator (29) is exact for the Euler model, in which v(k) acts over the tick
    [k, k+1] and u_DC(k) = k_V1 v(k+1) + k_V0 v(k). On the rig a held tick sees, on average,
    the v of its middle, v(k + 1/2), so the exact compensator wants k_V1 v(k + 3/2) +
    k_V0 v(k + 1/2), and eq. (31), causal, uses k_V1 v(k) + k_V0 v(k-1): 1.5 ticks late.
    For a v moving at a steady rate the difference is (k_V1 + k_V0) Δv, which the
    controller adds. Without it the motor's flow while it accelerates along a 1 s ramp
    leaves the torque ~1 N·m behind even on true states.
    """
    omega_dot = (tau_s_nm - p.d_v_nm_s_per_rad * x_hat[OMEGA_M] - x_hat[TAU_U]) / p.j_v_kg_m2
    return -2.0 * f_c_m3_per_rad * 1.5 * t_s_s * omega_dot
