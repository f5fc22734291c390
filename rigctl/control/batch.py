"""The controllers of rigctl.control.registry for B plants at once (a campaign's draws):
the feedforward (13), the SDRE PI (17)-(25) with the reference generator, the compensation
(27)-(31) and the SDRE observer (33)-(42), as rigctl/control/ has them.

Each member's numbers are those its own controller (HstController, GainScheduledPi) gives
on its own measurements, to the last bit. The observer's tick and the PI design's tick
(the design model, the gain, the compensation coefficients and A_wd - b_wd k_w') run
compiled, the same C per member as for one controller (rigctl/control/_observer.pyx,
rigctl/control/_feedback.pyx: kernels of B members). Every float operation of the
scalar laws around them is made here on arrays of shape (B,), in the same order, with
numpy's element-wise ufuncs (IEEE-exact like Python's float arithmetic; np.sin, cos, tan
and exp round as the math module's do, which tests/test_batch.py checks). Python's
``min(a, b)`` is ``np.where(b < a, b, a)`` (and max alike), ``a if c else b`` is
np.where. The members share the scenario (its references, T_s and controller weights);
their design models may differ (``stack``).

Where the scalar laws have a function of plain arithmetic, math functions and vector
entries, the batch calls it, with ``rigctl.control.sdc.ARRAYS`` for the math module: the
SDC functions, v of eq. 14, the rate limits and the reference state, the feedforward, Δv.
One text of each equation serves both. Written here again is what branches or keeps
state per member: the reference generator (np.where), the laws' clips and anti-windup.

Why a batch at all: a tick of one controller is a few compiled calls and plain-float
algebra, most of its time the interpreter's per-call overhead; over a batch the same
calls carry B members. The scalar laws stay the runtime's (a batch of one would cost the
real-time tick its speed); tests/test_batch.py holds the two to the same bits on the
campaign's draws for every controller, so neither can drift from the other.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigctl.control import _feedback
from rigctl.control.controller import initial_estimate
from rigctl.control.dare import BatchDareTracker
from rigctl.control.disturbance import DisturbanceCompensator, lumped_disturbance
from rigctl.control.feedforward import BentAxisFeedforward
from rigctl.control.gain_scheduled_pi import PiTuning, gain_schedule
from rigctl.control.lqr_pi import lqr_gain
from rigctl.control.observer import observer_kernel, sdc_coefficients
from rigctl.control.reference import (
    STENCIL_TICKS,
    ShapedReference,
    motor_flow_change,
    rate_limits,
    reference_state,
    stencil,
)
from rigctl.control.sdc import ARRAYS, f_c, f_pump
from rigctl.control.sdre_pi import design_model, feedback_kernel
from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M, Q_U

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams

BATCHED = ("full", "sdre_pi", "lqr_pi", "gs_pi")


def stack(models: list[RigParams]) -> RigParams:
    """One RigParams for the batch: a field the members share stays a float, one they
    differ in becomes an array (B,) of their values (elements broadcast as floats do)."""
    first = models[0]
    fields = {}
    for f in dataclasses.fields(first):
        values = [getattr(m, f.name) for m in models]
        if isinstance(values[0], float) and any(v != values[0] for v in values):
            fields[f.name] = np.array(values)
    return dataclasses.replace(first, **fields)


_min, _max = ARRAYS.min, ARRAYS.max


def _clip(v, lo, hi):
    """Python's min(max(v, lo), hi)."""
    return _min(_max(v, lo), hi)


def _full(value, batch):
    """A member value (float or (B,) array) as a (B,) array."""
    return np.broadcast_to(np.asarray(value, dtype=float), (batch,))


class BatchOutput(NamedTuple):
    """ControlOutput's fields of the trace and the eigenvalue maps, each (B, ...)."""

    u_p_v: np.ndarray
    u_m_v: np.ndarray
    u_fb_v: np.ndarray
    u_dc_v: np.ndarray
    x_hat: np.ndarray  # (B, 6), the prediction x̂(k)
    torque_est_nm: np.ndarray
    w_nm_s: np.ndarray
    a_closed_loop: np.ndarray  # (B, 3, 3)
    a_observer_error: np.ndarray  # (B, 6, 6)
    tau_ref_shaped_nm: np.ndarray
    u_m_wanted_v: np.ndarray


class LawOutput(NamedTuple):
    """What a controller's law gives its members (B, ...): BatchOutput without the
    observer's fields."""

    u_p_v: np.ndarray
    u_m_v: np.ndarray
    u_fb_v: np.ndarray
    u_dc_v: np.ndarray
    torque_est_nm: np.ndarray
    w_nm_s: np.ndarray
    a_closed_loop: np.ndarray
    tau_ref_shaped_nm: np.ndarray
    u_m_wanted_v: np.ndarray


def _initial_estimate(alpha_m_ref0: float, batch: int) -> np.ndarray:
    return np.tile(initial_estimate(alpha_m_ref0), (batch, 1))


class _Observer:
    """SdreObserver (rigctl.control.observer) over the batch: the same compiled tick per
    member."""

    def __init__(self, p: RigParams, weights: ControllerParams, t_s_s: float,
                 x_hat0: np.ndarray) -> None:  # fmt: skip
        self._p = p
        self.riccati = BatchDareTracker(np.eye(6), np.eye(2), len(x_hat0), tol=weights.dare_tol,
                                        max_iter=weights.dare_max_iter)  # fmt: skip
        self._kernel = observer_kernel(p, weights, t_s_s, self.riccati, x_hat0)

    @property
    def x_hat(self) -> np.ndarray:
        return self._kernel.x_hat

    def correct(self, dp_pa: np.ndarray, omega_m_rad_per_s: np.ndarray,
                omega_p: float) -> np.ndarray:  # fmt: skip
        """x̂(k|k) (B, 6), as SdreObserver.correct."""
        f = sdc_coefficients(self._kernel.x_hat, omega_p, self._p, ARRAYS)
        return self._kernel.correct(dp_pa, omega_m_rad_per_s, *f)

    def predict(self, u_p_v: np.ndarray, u_m_v: np.ndarray) -> np.ndarray:
        """x̂(k+1) by eq. (39), as SdreObserver.predict; returns A_ed - H C_m."""
        return self._kernel.predict(u_p_v, u_m_v)


class _Generator:
    """TorqueReferenceGenerator (rigctl.control.reference) over the batch: the given
    reference r is the scenario's, the same for all; the limits and the state per member."""

    def __init__(self, weights: ControllerParams, t_s_s: float, tau0_nm: np.ndarray) -> None:
        self._t_s = t_s_s
        pole = math.exp(-t_s_s / weights.ref_time_constant_s)
        self._k1 = (1.0 - pole) ** 2 / t_s_s**2
        self._k2 = (1.0 - pole) * (3.0 + pole) / (2.0 * t_s_s)
        batch = len(tau0_nm)
        self._tau = np.array(tau0_nm, dtype=float)
        self._rate = np.zeros(batch)
        self._accel = np.zeros(batch)
        self._jump_nm = weights.ref_jerk_max_nm_per_s3 * t_s_s**3
        self._lock_nm = 0.1 * self._jump_nm
        self._r_hist: tuple[float, float, float] | None = None
        self._passed = np.full(batch, STENCIL_TICKS)
        self.locked = np.zeros(batch, dtype=bool)

    def step(self, r_nm: float, rate_lo, rate_hi, a_max):
        """(τ_s, dτ_s/dt, d²τ_s/dt²) per member, as TorqueReferenceGenerator.step."""
        t_s = self._t_s
        r_rate, r_accel, followable = self._reference_rates(r_nm, rate_lo, rate_hi, a_max)
        drop = self.locked & ~followable
        self._rate = np.where(drop, 0.0, self._rate)
        self._accel = np.where(drop, 0.0, self._accel)
        tau = self._tau + t_s * self._rate + 0.5 * t_s * t_s * self._accel
        rate = self._rate + t_s * self._accel
        e = tau - r_nm
        locked = followable & (self.locked | (np.abs(e) <= self._lock_nm))
        self.locked = locked
        with np.errstate(invalid="ignore"):
            accel = r_accel - self._k1 * e - self._k2 * (rate - r_rate)
            next_rate = rate + t_s * accel
            toward = np.where(e > 0.0, -1.0, 1.0)
            closing_now = toward * (rate - r_rate)
            abs_e = np.abs(e)
            cap = _max(0.0, _min(2.0 * abs_e / t_s - closing_now, np.sqrt(a_max * abs_e)))
            closing = toward * (next_rate - r_rate)
            next_rate = np.where(closing > cap, r_rate - np.copysign(cap, e), next_rate)
            next_rate = _clip(next_rate, rate_lo, rate_hi)
            accel = _clip((next_rate - rate) / t_s, -a_max, a_max)
        out_tau = np.where(locked, r_nm, tau)
        out_rate = np.where(locked, r_rate, rate)
        out_accel = np.where(locked, r_accel, accel)
        self._tau, self._rate, self._accel = out_tau, out_rate, out_accel
        return out_tau, out_rate, out_accel

    def _reference_rates(self, r_nm: float, rate_lo, rate_hi, a_max):
        # the reference is the scenario's, one for all: its differences are plain floats
        rate, accel, jump, self._r_hist = stencil(r_nm, self._r_hist, self._t_s)
        passed = (abs(jump) <= self._jump_nm) & (rate_lo <= rate) & (rate <= rate_hi)
        self._passed = np.where(passed, self._passed + 1, 0)
        ok = self._passed >= STENCIL_TICKS
        return (np.where(ok, rate, 0.0), np.where(ok, _clip(accel, -a_max, a_max), 0.0), ok)


class _HstLaw:
    """HstController's law (rigctl.control.controller) over the batch, the observer
    apart, each member ``full``, ``sdre_pi`` (no compensation) or ``lqr_pi`` (a fixed
    gain, no compensation): ``names`` (B,). One law for the three, so that a campaign's
    task pays the per-tick cost of the calls once."""

    def __init__(self, model: RigParams, weights: ControllerParams, t_s_s: float,
                 alpha_m_ref0: float, names: np.ndarray) -> None:  # fmt: skip
        batch = len(names)
        self._p, self._t_s, self._weights, self._batch = model, t_s_s, weights, batch
        self._reference_state = weights.reference_state_feedforward
        self.feedforward = BentAxisFeedforward(model, t_s_s, alpha_m_ref0)  # arithmetic only
        self._compensated = names == "full"
        fixed = names == "lqr_pi"
        gains = np.zeros((batch, 3))
        for i in np.flatnonzero(fixed):  # lqr_gain takes one model: per member where they differ
            gains[i] = lqr_gain(_member(model, int(i)), weights, t_s_s)
        solved = np.where(fixed, -1, np.cumsum(~fixed) - 1)  # member i's tracker, if solved
        self.riccati = BatchDareTracker(np.eye(3), np.eye(1), int(np.count_nonzero(~fixed)),
                                        tol=weights.dare_tol,
                                        max_iter=weights.dare_max_iter)  # fmt: skip
        self._kernel = feedback_kernel(weights, t_s_s, self.riccati if (~fixed).any() else None,
                                       solved, gains)  # fmt: skip
        self._design_params = _feedback.pack(model)
        self.w_nm_s = np.zeros(batch)
        self.compensator = DisturbanceCompensator()
        x0 = _initial_estimate(alpha_m_ref0, batch)
        self.generator = (
            _Generator(weights, t_s_s, f_c(x0[:, ALPHA_M], model, ARRAYS) * x0[:, DP])
            if weights.reference_state_feedforward and weights.reference_generator else None
        )  # fmt: skip

    def step(self, x_pred, x, dp_pa, omega_p: float, torque_ref_nm: float,
             alpha_m_ref: float) -> LawOutput:  # fmt: skip
        """HstController.step's law for every member, on the observer's prediction
        ``x_pred`` and correction ``x`` (B, 6); the pump speed and the references shared."""
        p, t_s, batch = self._p, self._t_s, self._batch
        alpha_p, alpha_m, dp, omega_m, q_u = (x[:, i] for i in (ALPHA_P, ALPHA_M, DP, OMEGA_M, Q_U))

        u_m = self.feedforward.step(alpha_m_ref)
        torque_per_pa, f = f_c(alpha_m, p, ARRAYS), f_pump(alpha_p, omega_p, p, ARRAYS)
        k_w, k_v1, k_v0, a_cl = self._kernel.tick(f, torque_per_pa, self._design_params,
                                                  self._compensated)  # fmt: skip
        k0, k1, k2 = k_w[:, 0], k_w[:, 1], k_w[:, 2]
        w = self.w_nm_s
        v = lumped_disturbance(alpha_m, omega_m, q_u, p, ARRAYS)
        tau_ref, (ap_ref, dp_ref, u_ref) = self._reference(torque_ref_nm, torque_per_pa, f, v,
                                                           omega_p)  # fmt: skip
        u_fb = u_ref - (k0 * (alpha_p - ap_ref) + k1 * (dp - dp_ref) + k2 * w)
        u_dc = self.compensator.step(v, k_v1, k_v0)
        if self.generator is not None:  # x.T: motor_flow_change indexes x̂ by entry
            u_fb = u_fb + (k_v1 + k_v0) * motor_flow_change(tau_ref, torque_per_pa, x.T, t_s, p)
        u_p_wanted = u_fb + u_dc
        u_p = _clip(u_p_wanted, -p.u_p_limit_v, p.u_p_limit_v)
        u_m_wanted = _full(u_m, batch)
        u_m_clipped = _clip(u_m_wanted, -p.u_m_limit_v, p.u_m_limit_v)

        torque = torque_per_pa * dp
        saturation = ((u_p_wanted > p.u_p_limit_v).astype(int)
                      - (u_p_wanted < -p.u_p_limit_v).astype(int))  # fmt: skip
        step = t_s * (tau_ref - torque)
        held = (saturation != 0) & (-k2 * step * saturation > 0.0)
        self.w_nm_s = np.where(held, w, w + step)
        return LawOutput(u_p, u_m_clipped, u_fb, u_dc, torque, w, a_cl, tau_ref, u_m_wanted)

    def _reference(self, torque_ref_nm: float, torque_per_pa, f, v, omega_p: float):
        """HstController._reference: τ to track and (α_P,r, Δp_r, u_r) per member."""
        p, w, batch = self._p, self._weights, self._batch
        if self.generator is None:
            dp_ref = torque_ref_nm / torque_per_pa if self._reference_state else np.zeros(batch)
            return _full(torque_ref_nm, batch), (np.zeros(batch), dp_ref, np.zeros(batch))
        limits = rate_limits(torque_per_pa, f, omega_p, v, p, w, ARRAYS)
        shaped = ShapedReference(*self.generator.step(torque_ref_nm, *limits))
        return shaped.tau_nm, reference_state(shaped, torque_per_pa, f, self._t_s, p, ARRAYS)


def _member(p: RigParams, i: int) -> RigParams:
    """Member i's RigParams out of a stacked one."""
    return dataclasses.replace(p, **{f.name: float(getattr(p, f.name)[i])
                                     for f in dataclasses.fields(p)
                                     if isinstance(getattr(p, f.name), np.ndarray)})  # fmt: skip


class _GsPiLaw:
    """GainScheduledPi's law (rigctl.control.gain_scheduled_pi) over the batch, the
    observer apart."""

    def __init__(self, model: RigParams, weights: ControllerParams, t_s_s: float,
                 alpha_m_ref0: float, batch: int) -> None:  # fmt: skip
        self._p, self._t_s, self._batch = model, t_s_s, batch
        tuning = PiTuning.of(weights)
        shared = all(not isinstance(getattr(model, f.name), np.ndarray)
                     for f in dataclasses.fields(model))  # fmt: skip
        members = [model] if shared else [_member(model, i) for i in range(batch)]
        self._schedules = [gain_schedule(m, t_s_s, tuning) for m in members]
        self.feedforward = BentAxisFeedforward(model, t_s_s, alpha_m_ref0)
        self._alpha_m = float(alpha_m_ref0)
        self._u_p_v = np.zeros(batch)
        self._e_prev_nm: np.ndarray | None = None

    def step(self, x_pred, x, dp_pa, omega_p: float, torque_ref_nm: float,
             alpha_m_ref: float) -> LawOutput:  # fmt: skip
        """GainScheduledPi.step's law for every member: on the measured Δp, with the
        prediction ``x_pred`` for the design model (the correction ``x`` unused)."""
        p, t_s, batch = self._p, self._t_s, self._batch
        u_m_wanted = _full(self.feedforward.step(alpha_m_ref), batch)
        alpha_m, self._alpha_m = self._alpha_m, alpha_m_ref
        torque_per_pa = f_c(alpha_m, p, ARRAYS)
        torque = torque_per_pa * dp_pa
        e = torque_ref_nm - torque
        gains = [s.gains(alpha_m, omega_p) for s in self._schedules]
        k_p = np.array([g[0] for g in gains]) if len(gains) > 1 else gains[0][0]
        k_i = np.array([g[1] for g in gains]) if len(gains) > 1 else gains[0][1]
        de = np.zeros(batch) if self._e_prev_nm is None else e - self._e_prev_nm
        u_p_wanted = self._u_p_v + k_p * de + k_i * t_s * e
        u_p = _clip(u_p_wanted, -p.u_p_limit_v, p.u_p_limit_v)
        u_m = _clip(u_m_wanted, -p.u_m_limit_v, p.u_m_limit_v)
        self._u_p_v, self._e_prev_nm = u_p, e
        k_w = np.zeros((batch, 3))
        k_w[:, 1] = k_p * torque_per_pa
        k_w[:, 2] = -k_i
        m = design_model(x_pred[:, ALPHA_P], alpha_m, omega_p, t_s, p, ARRAYS)
        a_wd, b_wd = m.a_wd, m.b_wd
        return LawOutput(u_p, u_m, u_p_wanted, np.zeros(batch), torque, (u_p - k_p * e) / k_i,
                         a_wd - b_wd[:, :, None] * k_w[:, None, :], _full(torque_ref_nm, batch),
                         u_m_wanted)  # fmt: skip


class BatchControllers:
    """Registry controllers over a batch whose members may run different ones (a
    campaign's draws under every controller): member i runs ``names[i]``, designed on
    ``models[i]``. The observer, the same for every controller, is one over all members;
    each controller's law runs on its own members. Each member's numbers are its own
    controller's, as alone (module docstring)."""

    def __init__(self, names: Sequence[str], models: Sequence[RigParams],
                 weights: ControllerParams, t_s_s: float, alpha_m_ref0: float) -> None:  # fmt: skip
        unknown = sorted(set(names) - set(BATCHED))
        if unknown:
            raise ValueError(f"no batch form of controller {unknown[0]!r} "
                             f"(one of {', '.join(BATCHED)})")  # fmt: skip
        self._batch = len(names)
        self.observer = _Observer(stack(models), weights, t_s_s,
                                  _initial_estimate(alpha_m_ref0, len(names)))  # fmt: skip
        kinds = np.array(["gs_pi" if n == "gs_pi" else "hst" for n in names])
        self._laws = []
        for kind in dict.fromkeys(kinds.tolist()):  # in order of first appearance
            where = _where(kinds == kind)
            group = [models[i] for i in np.arange(len(names))[where]]
            law = (_GsPiLaw(stack(group), weights, t_s_s, alpha_m_ref0, len(group))
                   if kind == "gs_pi"
                   else _HstLaw(stack(group), weights, t_s_s, alpha_m_ref0,
                                np.asarray(names)[where]))  # fmt: skip
            self._laws.append((where, law))

    def step(self, dp_pa, omega_m_rad_per_s, omega_p_rad_per_s: float, torque_ref_nm: float,
             alpha_m_ref: float) -> BatchOutput:  # fmt: skip
        """The controllers' step for every member: dp_pa and omega_m_rad_per_s (B,), the
        pump speed and the references shared. The observer's correction depends on the
        measurements alone, so it comes first for all (GainScheduledPi makes it after its
        law: the same numbers)."""
        omega_p = omega_p_rad_per_s
        x_pred = self.observer.x_hat
        corrected = self.observer.correct(dp_pa, omega_m_rad_per_s, omega_p)
        outs = [(where, law.step(x_pred[where], corrected[where], dp_pa[where], omega_p,
                                 torque_ref_nm, alpha_m_ref))
                for where, law in self._laws]  # fmt: skip
        out = outs[0][1] if len(outs) == 1 else self._gather(outs)
        a_err = self.observer.predict(out.u_p_v, out.u_m_v)
        return BatchOutput(out.u_p_v, out.u_m_v, out.u_fb_v, out.u_dc_v, x_pred, out.torque_est_nm,
                           out.w_nm_s, out.a_closed_loop, a_err, out.tau_ref_shaped_nm,
                           out.u_m_wanted_v)  # fmt: skip

    def _gather(self, outs) -> LawOutput:
        """One LawOutput of all members out of the laws' own."""
        fields = []
        for f, first in enumerate(outs[0][1]):
            whole = np.empty((self._batch, *np.shape(first)[1:]))
            for where, out in outs:
                whole[where] = out[f]
            fields.append(whole)
        return LawOutput(*fields)


def _where(mask: np.ndarray) -> slice | np.ndarray | None:
    """The members of ``mask``: a slice if they are consecutive (views, no copies), None
    if there are none."""
    index = np.flatnonzero(mask)
    if not index.size:
        return None
    if index[-1] - index[0] + 1 == len(index):
        return slice(int(index[0]), int(index[-1]) + 1)
    return index
