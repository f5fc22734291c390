"""The closed loop of Fig. 6 around the virtual plant, in virtual time (no sleeping).

Measurements and commands are quantised by the DBC's resolutions, exactly as a CAN round
trip would quantise them, so a run over the bus in lockstep gives the same numbers.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from drivers.codec import (
    DP_SIGNAL,
    OMEGA_M_SIGNAL,
    OMEGA_P_SIGNAL,
    U_M_SIGNAL,
    U_P_SIGNAL,
    quantiser,
)
from rigctl.control.controller import ControlOutput, HstController
from rigctl.params import Scenario
from rigctl.runtime.safety import SafetyState
from rigctl.telemetry.record import Sink, TickRecord
from virtual_rig.plant import HstPlant, initial_plant_state

if TYPE_CHECKING:
    from rigctl.telemetry.rerun_sink import RigTruthLogger

SETTLE_S = 2.0  # the start-up transient left out of the error metrics

# What the controller knows at tick k; the runtime logs the same columns.
CONTROL_COLUMNS = (
    "t_s",
    "tau_ref_nm",
    "alpha_m_ref",
    "omega_p_meas_rad_per_s",
    "dp_meas_pa",
    "omega_m_meas_rad_per_s",
    "tau_est_nm",
    "alpha_p_est",
    "alpha_m_est",
    "dp_est_pa",
    "omega_m_est_rad_per_s",
    "q_u_est_m3_per_s",
    "tau_u_est_nm",
    "u_p_v",
    "u_m_v",
    "u_fb_v",
    "u_dc_v",
)
# What only the plant knows at tick k; the virtual rig logs the same columns.
PLANT_COLUMNS = (
    "omega_p_rad_per_s",
    "tau_true_nm",
    "alpha_p_true",
    "alpha_m_true",
    "dp_true_pa",
    "omega_m_true_rad_per_s",
    "q_u_true_m3_per_s",
    "tau_u_true_nm",
)
TRACE_COLUMNS = CONTROL_COLUMNS + PLANT_COLUMNS
COL = {name: i for i, name in enumerate(TRACE_COLUMNS)}


def control_row(
    t: float, tau_ref: float, alpha_ref: float, measured: tuple[float, float, float],
    out: ControlOutput, u_p: float, u_m: float,
) -> tuple[float, ...]:  # fmt: skip
    """CONTROL_COLUMNS of one tick; ``measured`` = (ω_P, Δp, ω_M) as the controller got them."""
    return (t, tau_ref, alpha_ref, *measured, out.torque_est_nm, *out.x_hat,
            u_p, u_m, out.u_fb_v, out.u_dc_v)  # fmt: skip


def plant_row(plant: HstPlant, omega_p: float) -> tuple[float, ...]:
    """PLANT_COLUMNS of the plant's present state."""
    return (omega_p, plant.torque_nm(), *plant.x, *plant.disturbances(omega_p))


@dataclass(frozen=True)
class SimResult:
    scenario: Scenario
    trace: np.ndarray  # (ticks, len(TRACE_COLUMNS))
    a_closed_loop: np.ndarray  # (ticks, 3, 3): A_wd - b_wd k_w' of every tick
    a_observer_error: np.ndarray  # (ticks, 6, 6): A_ed - H C_m of every tick
    wall_time_s: float

    def column(self, name: str) -> np.ndarray:
        return self.trace[:, COL[name]]


def simulate(
    scenario: Scenario,
    progress: Callable[[int], None] | None = None,
    sink: Sink | None = None,
    truth: RigTruthLogger | None = None,
) -> SimResult:
    """Run the scenario's closed loop; ``progress(ticks_done)`` is called now and then.
    A telemetry ``sink`` gets every tick as the runtime's would, ``truth`` the plant's."""
    sc = scenario
    t_s = sc.t_s_s
    q_dp, q_om, q_op = quantiser(DP_SIGNAL), quantiser(OMEGA_M_SIGNAL), quantiser(OMEGA_P_SIGNAL)
    q_up, q_um = quantiser(U_P_SIGNAL), quantiser(U_M_SIGNAL)

    alpha_m0 = sc.alpha_m_ref(0.0)
    plant = HstPlant(sc.plant, initial_plant_state(alpha_m0), seed=sc.seed)
    ctrl = HstController(sc.model, sc.controller, t_s, alpha_m0)
    trace = np.empty((sc.ticks, len(TRACE_COLUMNS)))
    a_cl = np.empty((sc.ticks, 3, 3))
    a_err = np.empty((sc.ticks, 6, 6))

    start = time.perf_counter()
    for k in range(sc.ticks):
        t = k * t_s
        omega_p = sc.omega_p_rad_per_s(t)
        tau_ref, alpha_ref = sc.tau_m_ref_nm(t), sc.alpha_m_ref(t)
        dp_meas, om_meas = plant.measure()
        measured = (q_op(omega_p), q_dp(dp_meas), q_om(om_meas))

        out = ctrl.step(measured[1], measured[2], measured[0], tau_ref, alpha_ref)
        u_p, u_m = q_up(out.u_p_v), q_um(out.u_m_v)

        truth_row = plant_row(plant, omega_p)
        trace[k] = control_row(t, tau_ref, alpha_ref, measured, out, u_p, u_m) + truth_row
        if sink is not None:
            sink.tick(TickRecord(k, t, time.time(), tau_ref, alpha_ref, *measured, out, u_p, u_m,
                                 0.0, 0.0, SafetyState.RUNNING))  # fmt: skip
        if truth is not None:
            truth.log(k, t, dict(zip(PLANT_COLUMNS, truth_row, strict=True)))
        a_cl[k], a_err[k] = out.a_closed_loop, out.a_observer_error
        plant.step(u_p, u_m, omega_p, t_s)
        if progress is not None and (k + 1) % 200 == 0:
            progress(k + 1)
    return SimResult(sc, trace, a_cl, a_err, time.perf_counter() - start)


def assemble(
    scenario: Scenario,
    control: np.ndarray,
    plant: np.ndarray,
    a_closed_loop: np.ndarray,
    a_observer_error: np.ndarray,
    wall_time_s: float,
) -> SimResult:
    """The result of a run whose two halves were logged apart: the controller's
    CONTROL_COLUMNS and the rig's PLANT_COLUMNS, tick by tick."""
    ticks = min(len(control), len(plant))
    trace = np.hstack((control[:ticks], plant[:ticks]))
    return SimResult(scenario, trace, a_closed_loop[:ticks], a_observer_error[:ticks], wall_time_s)


def spectral_radii(matrices: np.ndarray) -> np.ndarray:
    """Spectral radius of each matrix of a stack (one batched LAPACK call)."""
    return np.abs(np.linalg.eigvals(matrices)).max(axis=-1)


def _rms(x: np.ndarray) -> float:
    """NaN for no samples (a run shorter than SETTLE_S has no settled ones)."""
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    return float(np.abs(x).max()) if x.size else math.nan


def report(result: SimResult) -> dict[str, float | int | str]:
    """The run's figures; every key but ``wall_time_s`` and ``realtime_factor`` is a pure
    function of the scenario (same seed, same bytes)."""
    r = result
    settled = r.column("t_s") >= SETTLE_S
    c = {name: r.column(name)[settled] for name in TRACE_COLUMNS}
    torque_err = c["tau_true_nm"] - c["tau_ref_nm"]
    tau_ref = r.column("tau_ref_nm")
    duration = r.trace.shape[0] * r.scenario.t_s_s
    span = float(tau_ref.max() - tau_ref.min())  # 0 for a constant torque reference
    return {
        "scenario": r.scenario.name,
        "ticks": int(r.trace.shape[0]),
        "torque_rms_error_nm": _rms(torque_err),
        "torque_max_error_nm": _max_abs(torque_err),
        "torque_range_nm": span,
        "torque_rms_error_percent_of_range": 100.0 * _rms(torque_err) / span if span else math.nan,
        "alpha_m_rms_error": _rms(c["alpha_m_true"] - c["alpha_m_ref"]),
        "alpha_p_rms_estimation_error": _rms(c["alpha_p_est"] - c["alpha_p_true"]),
        "alpha_m_rms_estimation_error": _rms(c["alpha_m_est"] - c["alpha_m_true"]),
        "q_u_rms_estimation_error_m3_per_s": _rms(c["q_u_est_m3_per_s"] - c["q_u_true_m3_per_s"]),
        "tau_u_rms_estimation_error_nm": _rms(c["tau_u_est_nm"] - c["tau_u_true_nm"]),
        "max_abs_alpha_p": float(np.abs(r.column("alpha_p_true")).max()),
        "min_alpha_m": float(r.column("alpha_m_true").min()),
        "max_abs_u_p_v": float(np.abs(r.column("u_p_v")).max()),
        "max_closed_loop_spectral_radius": float(spectral_radii(r.a_closed_loop).max()),
        "max_observer_spectral_radius": float(spectral_radii(r.a_observer_error).max()),
        "wall_time_s": r.wall_time_s,
        "realtime_factor": duration / r.wall_time_s if r.wall_time_s > 0 else math.inf,
    }


TIMING_KEYS = ("wall_time_s", "realtime_factor")


def report_text(result: SimResult) -> str:
    """The report without its timing keys, as JSON: a pure function of the scenario, so two
    runs of one scenario (in process, over a bus) compare byte for byte."""
    rep = report(result)
    return json.dumps({k: v for k, v in rep.items() if k not in TIMING_KEYS}, sort_keys=True)
