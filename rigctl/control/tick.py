"""One tick of the controller, the same for ``rigctl sim``, the runtime and replay.

:func:`scenario_controller` builds the controller of a scenario, :func:`control_tick`
runs tick k on its measurements: the scenario's references at k·T_s, the step of
Fig. 6, and the commands as the rig profile's frames quantise them on the bus. Its
:class:`ControlTick` is the tick's record: the trace row and the recording's tick message
are made from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from drivers.profile import Quantisers, shipped_quantisers
from rigctl.control.controller import ControlOutput
from rigctl.control.registry import Controller, make_controller
from rigctl.names import ALPHA_M, DP, OMEGA_M, X_HAT_SIZE, Measurements

if TYPE_CHECKING:
    from rigctl.params import Scenario


def scenario_controller(
    sc: Scenario, tick: int = 0, x_hat0: np.ndarray | None = None
) -> Controller:
    """The controller of scenario ``sc`` (its ``controller_name``, rigctl.control.registry)
    started at tick ``tick``: the bent-axis feedforward at the reference α_M,d(k·T_s); x̂
    from ``x_hat0`` (a re-arm), else the rig at rest."""
    alpha_m_ref0 = sc.alpha_m_ref(tick * sc.t_s_s)
    return make_controller(sc.controller_name, sc.model, sc.controller, sc.t_s_s, alpha_m_ref0,
                           x_hat0)  # fmt: skip


def rearm_estimate(alpha_m: float, measured: Measurements) -> np.ndarray:
    """x̂ for a controller re-armed on a running rig: α_M as last estimated, Δp and ω_M
    as measured, swashplate neutral, no disturbance."""
    x = np.zeros(X_HAT_SIZE)
    x[ALPHA_M], x[DP], x[OMEGA_M] = alpha_m, measured.dp_pa, measured.omega_m_rad_per_s
    return x


@dataclass(frozen=True)
class ControlTick:
    """Tick k: its inputs, the controller's internals and the commands."""

    tick: int
    t_s: float  # k·T_s, the scenario's clock
    tau_ref_nm: float  # the scenario's references at t_s
    alpha_m_ref: float
    measured: Measurements  # as the controller got them (quantised by the bus)
    output: ControlOutput
    quantisers: Quantisers  # the rig profile's: what its command frames carry

    # Quantised on first use: a non-finite command has no DBC value, and the runtime
    # judges it (a NUMERICAL fault) before anything is sent.
    @cached_property
    def u_p_sent_v(self) -> float:
        """u_P as the profile's command frame carries it."""
        return self.quantisers.u_p_v(self.output.u_p_v)

    @cached_property
    def u_m_sent_v(self) -> float:
        """u_M as the profile's command frame carries it."""
        return self.quantisers.u_m_v(self.output.u_m_v)

    def row(self) -> tuple[float, ...]:
        """The tick's CONTROL_COLUMNS (rigctl.names), the commands as sent; plain floats
        (numpy scalars in a tuple assigned to an array row leave ~200 B each in numpy's
        caches, which tracemalloc counts)."""
        m, o = self.measured, self.output
        return (self.t_s, self.tau_ref_nm, self.alpha_m_ref, m.omega_p_rad_per_s, m.dp_pa,
                m.omega_m_rad_per_s, o.torque_est_nm, *o.x_hat.tolist(),
                self.u_p_sent_v, self.u_m_sent_v, o.u_fb_v, o.u_dc_v, o.tau_ref_shaped_nm,
                o.w_nm_s, o.u_m_wanted_v)  # fmt: skip


def control_tick(
    ctrl: Controller,
    sc: Scenario,
    k: int,
    measured: Measurements,
    quantisers: Quantisers | None = None,
) -> ControlTick:
    """Tick ``k`` of scenario ``sc``: the references at k·T_s and one step of ``ctrl``
    (which advances its observer, integrator and filters by one tick).

    Parameters
    ----------
    ctrl : Controller
        The scenario's controller (see :func:`scenario_controller`); changed in place.
    sc : Scenario
        Gives T_s and the references τ_M,ref(t) [N·m] and α_M,d(t).
    k : int
        The tick; t = k·T_s [s].
    measured : Measurements
        Δp [Pa], ω_M [rad/s], ω_P [rad/s] as received.
    quantisers : Quantisers, optional
        The rig profile's (drivers.profile), by which the commands are quantised as its
        frames carry them; the shipped layout's by default.

    Returns
    -------
    ControlTick
        The tick's record; its ``output`` holds the commands u_P, u_M [V] as computed.

    Raises
    ------
    DareError, numpy.linalg.LinAlgError, ArithmeticError, ValueError
        From the laws, on inputs they cannot solve (see ``HstController.step`` and the baselines').
    """
    t = k * sc.t_s_s
    tau_ref, alpha_ref = sc.tau_m_ref_nm(t), sc.alpha_m_ref(t)
    out = ctrl.step(*measured, tau_ref, alpha_ref)
    q = shipped_quantisers() if quantisers is None else quantisers
    return ControlTick(k, t, tau_ref, alpha_ref, measured, out, q)
