"""The runtime's safety vocabulary and its decisions, as plain objects: states and their
transitions, causes, the check on each tick's estimate and commands, and the safe-stop
commands. Nothing here reads a clock or the bus: the loop passes the tick in.
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np

from drivers.profile import shipped_quantisers
from rigctl.errors import RigctlError
from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M

if TYPE_CHECKING:
    from collections.abc import Callable

    from rigctl.control.controller import ControlOutput
    from rigctl.params import RigParams


class SafetyState(enum.IntEnum):
    """As in the heartbeat frame's HB_STATE."""

    INIT = 0  # waiting for every sensor
    ARMED = 1  # every sensor on cycle, a controller built
    RUNNING = 2  # the laws command the rig
    SAFE_STOP = 3  # the safe values command it


# The transitions the loop may make. SAFE_STOP is reachable from every state (a stop or a
# fault can come at any point); SAFE_STOP -> SAFE_STOP records a refused re-arm.
TRANSITIONS: dict[SafetyState, frozenset[SafetyState]] = {
    SafetyState.INIT: frozenset({SafetyState.ARMED, SafetyState.SAFE_STOP}),
    SafetyState.ARMED: frozenset({SafetyState.RUNNING, SafetyState.SAFE_STOP}),
    SafetyState.RUNNING: frozenset({SafetyState.SAFE_STOP}),
    SafetyState.SAFE_STOP: frozenset({SafetyState.SAFE_STOP, SafetyState.ARMED}),
}


class TransitionError(RigctlError):
    """A transition outside TRANSITIONS: a defect of the loop."""


def check_transition(old: SafetyState, new: SafetyState) -> None:
    """Raises TransitionError unless TRANSITIONS allows ``old`` -> ``new``."""
    if new not in TRANSITIONS[old]:
        raise TransitionError(f"no transition {old.name} -> {new.name}")


class Cause(enum.IntEnum):
    """Why the loop left RUNNING: the heartbeat's HB_FAULT and the process exit code."""

    NONE = 0
    RIG_LOST = 3  # a sensor without new valid frames
    SENSOR_STUCK = 4
    NUMERICAL = 5  # observer or SDRE failure, or an implausible estimate
    BUS_ERROR = 6
    SECOND_SENDER = 7  # another node sends with the controller's or a sensor's frame id
    DP_LIMIT = 8  # a measured |Δp| beyond the run's abort limit (a jog's dp_abort_pa)
    DEADMAN = 9  # a jog's operator stopped confirming (rigctl jog --deadman-s)
    INTERNAL = 70  # a defect of rigctl itself (sysexits' EX_SOFTWARE), caught in the loop


class SafetyFault(RigctlError, RuntimeError):
    """A reason to leave RUNNING for the safe state, with its cause (the exit code)."""

    def __init__(self, cause: Cause, message: str) -> None:
        super().__init__(message)
        self.cause = cause


def plausibility_error(x_hat: np.ndarray, p: RigParams) -> str | None:
    """Why an estimate is outside the physical envelope (25 % beyond the rig's limits)."""
    x = x_hat.tolist()  # plain floats: a tick's checks in a few µs, not numpy calls
    if not all(map(math.isfinite, x)):
        return f"estimate not finite: {x_hat}"
    span = p.omega_m_max_rad_per_s - p.omega_m_min_rad_per_s
    limits = (
        ("α_P", x[ALPHA_P], -1.25, 1.25),
        ("α_M", x[ALPHA_M], p.eps_m - 0.25, 1.25),
        ("Δp", x[DP], -1.25 * p.dp_max_pa, 1.25 * p.dp_max_pa),
        ("ω_M", x[OMEGA_M], p.omega_m_min_rad_per_s - 0.25 * span,
         p.omega_m_max_rad_per_s + 0.25 * span),
    )  # fmt: skip
    for name, value, lo, hi in limits:
        if not lo <= value <= hi:
            return f"estimated {name} = {value:.4g} outside [{lo:.4g}, {hi:.4g}]"
    return None


def numerical_error(out: ControlOutput, p: RigParams) -> str | None:
    """Why a tick's output must not reach the rig: an implausible estimate, or a
    non-finite command or gain."""
    error = plausibility_error(out.x_hat, p)
    if error is None and not all(map(math.isfinite, (out.u_p_v, out.u_m_v, *out.k_w.tolist()))):
        error = f"non-finite command or gain: u_P {out.u_p_v}, u_M {out.u_m_v}, k_w {out.k_w}"
    return error


class SafeStop:
    """The safe commands, decided once per tick from what the loop tells it.

    u_P goes toward 0 V (the swashplate to neutral) at ``ramp_u_p_v_per_s`` from the last
    u_P sent (at once with 0); u_M holds the last plausible estimate of the bent-axis
    angle, as the DBC quantises it.

    Parameters
    ----------
    ramp_u_p_v_per_s : float
        The ramp of u_P [V/s]; 0: at once.
    t_s_s : float
        The tick [s].
    k_m_per_v : float
        The bent-axis servo's gain [1/V], from angle to u_M.
    alpha_m : float
        The bent-axis angle held until the first plausible estimate (normalised).
    quantise_u_m : callable, optional
        u_M [V] as the rig profile's command frame carries it (the shipped layout's by
        default), so that the safe u_M is exactly what goes on the bus.
    """

    def __init__(
        self,
        ramp_u_p_v_per_s: float,
        t_s_s: float,
        k_m_per_v: float,
        alpha_m: float,
        quantise_u_m: Callable[[float], float] | None = None,
    ) -> None:
        self._step_v = ramp_u_p_v_per_s * t_s_s
        self._k_m_per_v = k_m_per_v
        self._quantise_u_m = shipped_quantisers().u_m_v if quantise_u_m is None else quantise_u_m
        self.u_p_v = 0.0  # the ramping safe u_P, from the last u_P sent
        self.alpha_m = alpha_m  # the last estimate of α_M that passed the plausibility check
        self._last: tuple[int, float] | None = None  # (tick, u_P) of the last safe commands

    def plausible(self, alpha_m: float) -> None:
        """A RUNNING tick's estimate of α_M passed the plausibility check: u_M holds it."""
        self.alpha_m = alpha_m

    def sent(self, u_p_v: float) -> None:
        """A RUNNING tick sent ``u_p_v`` [V] (as quantised): the ramp starts from it."""
        self.u_p_v = u_p_v

    def commands(self, tick: int) -> tuple[float, float] | None:
        """(u_P, u_M) [V] for tick ``tick``, one ramp step on from the last; None when they
        went out in this tick already (unless :meth:`release` asked for 0 V since)."""
        last = self._last
        if last is not None and last[0] == tick and (last[1] == 0.0 or self.u_p_v != 0.0):
            return None
        u_p = self.u_p_v
        step = self._step_v
        self.u_p_v = 0.0 if step == 0.0 or abs(u_p) <= step else u_p - step * np.sign(u_p)
        self._last = (tick, self.u_p_v)
        return self.u_p_v, self._quantise_u_m(self.alpha_m / self._k_m_per_v)

    @property
    def at_zero(self) -> bool:
        """u_P has reached 0 V."""
        return self.u_p_v == 0.0

    def release(self) -> None:
        """Leaving: the amplifier holds what is sent last, so that is 0 V at once."""
        self.u_p_v = 0.0
