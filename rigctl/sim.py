"""The closed loop of Fig. 6 around the virtual plant, in virtual time (no sleeping).

Measurements and commands are quantised by the rig profile's ranges and resolutions,
exactly as a CAN round trip of its frames would quantise them, so a run over the bus in
lockstep on that profile gives the same numbers.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.profile import (
    Profile,
    Quantisers,
    RoleCodec,
    default_role_codec,
    shipped_profile,
    shipped_quantisers,
)
from rigctl.control.sdc import f_c
from rigctl.control.tick import control_tick, scenario_controller
from rigctl.names import COL, CONTROL_COLUMNS, PLANT_COLUMNS, TRACE_COLUMNS, Measurements
from rigctl.params import RigParams, Scenario
from rigctl.runtime.safety import SafetyState
from rigctl.telemetry.record import Sink, TickRecord
from virtual_rig.plant import (
    HstPlant,
    PlantParams,
    disturbances,
    initial_plant_state,
    integrate,
    plant_row,
    torque_nm,
)

__all__ = ["COL", "CONTROL_COLUMNS", "PLANT_COLUMNS", "TRACE_COLUMNS"]  # the trace's schema

if TYPE_CHECKING:
    from rigctl.runtime.loop import Outcome
    from rigctl.telemetry.rerun_link import RigTruthLogger

SETTLE_S = 2.0  # the start-up transient left out of the error metrics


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
    quantisers: Quantisers | None = None,
) -> SimResult:
    """Run the scenario's closed loop; ``progress(ticks_done)`` is called now and then.
    A telemetry ``sink`` gets every tick as the runtime's would, ``truth`` the plant's;
    measurements and commands are quantised by ``quantisers`` (a rig profile's; the
    shipped layout's by default)."""
    sc = scenario
    t_s = sc.t_s_s
    q = shipped_quantisers() if quantisers is None else quantisers

    plant = HstPlant(sc.plant, initial_plant_state(sc.alpha_m_ref(0.0)), seed=sc.seed)
    ctrl = scenario_controller(sc)
    trace = np.empty((sc.ticks, len(TRACE_COLUMNS)))
    a_cl = np.empty((sc.ticks, 3, 3))
    a_err = np.empty((sc.ticks, 6, 6))

    start = time.perf_counter()
    for k in range(sc.ticks):
        omega_p = sc.omega_p_rad_per_s(k * t_s)
        dp_meas, om_meas = plant.measure()
        measured = Measurements(q.dp_pa(dp_meas), q.omega_m_rad_per_s(om_meas),
                                q.omega_p_rad_per_s(omega_p))  # fmt: skip
        tick = control_tick(ctrl, sc, k, measured, q)
        out = tick.output

        truth_row = plant_row(plant, omega_p)
        trace[k] = tick.row() + truth_row
        if sink is not None:
            sink.tick(TickRecord(tick, time.time(), 0.0, 0.0, SafetyState.RUNNING))
        if truth is not None:
            truth.log(k, tick.t_s, dict(zip(PLANT_COLUMNS, truth_row, strict=True)))
        a_cl[k], a_err[k] = out.a_closed_loop, out.a_observer_error
        plant.step(tick.u_p_sent_v, tick.u_m_sent_v, omega_p, t_s)
        if progress is not None and (k + 1) % 200 == 0:
            progress(k + 1)
    return SimResult(sc, trace, a_cl, a_err, time.perf_counter() - start)


@functools.cache
def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed blocks of up to 32 MiB in the heap (mallopt).

    By default it hands every freed block above its mmap threshold back to the kernel and
    maps it again on the next allocation. A batch's temporaries (~1 MB each, hundreds a
    tick) then cost a page fault per 4 KiB: a fifth of simulate_batch's time went to the
    kernel (200 runs of 30 s: 0.73 s of 4.7 s, 198 000 faults; 0.05 s and 3 600 with
    the thresholds raised). Process-wide, once; False where glibc is not the allocator.
    The real-time controller never calls it (its memory is locked on fault instead)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(
        libc.mallopt(m_mmap_threshold, 32 << 20) and libc.mallopt(m_trim_threshold, 64 << 20)
    )


def simulate_batch(
    scenarios: Sequence[Scenario], codec: RoleCodec | None = None
) -> list[SimResult]:
    """``simulate`` of each scenario, all at once, each result equal to its own run's to
    the last bit (tests/test_batch.py): the scenarios differ only in their plants, design
    models, noise seeds and controllers (a campaign's draws under every controller), and
    the controllers run in their batch form (rigctl.control.batch). ``codec``: the rig
    profile whose frames quantise (the shipped one's by default). ValueError if the
    scenarios differ otherwise, or for a value simulate would refuse (a NaN to quantise;
    the caller runs those one by one)."""
    from rigctl.control.batch import BatchControllers, stack

    keep_freed_memory()
    sc = scenarios[0]
    shared = ("name", "duration_s", "t_s_s", "tau_m_ref_nm", "alpha_m_ref", "omega_p_rad_per_s",
              "controller")  # fmt: skip
    for other in scenarios[1:]:
        differ = [f for f in shared if getattr(other, f) != getattr(sc, f)]
        if differ:
            raise ValueError(f"a batch shares its scenario; {other.name} differs in {differ}")
    batch, t_s = len(scenarios), sc.t_s_s
    codec = default_role_codec() if codec is None else codec
    q, qa = codec.quantisers(), codec.array_quantisers()
    plant_p = stack([s.plant for s in scenarios])
    plants = PlantParams(plant_p)
    # each member's sensor noise, the draws its HstPlant would make tick by tick
    noise = np.stack([np.random.default_rng(s.seed).standard_normal((sc.ticks, 2))
                      for s in scenarios])  # fmt: skip
    x = tuple(np.full(batch, v) for v in initial_plant_state(sc.alpha_m_ref(0.0)))
    ctrl = BatchControllers([s.controller_name for s in scenarios], [s.model for s in scenarios],
                            sc.controller, t_s, sc.alpha_m_ref(0.0))  # fmt: skip
    trace = np.empty((batch, sc.ticks, len(TRACE_COLUMNS)))
    a_cl = np.empty((batch, sc.ticks, 3, 3))
    a_err = np.empty((batch, sc.ticks, 6, 6))
    start = time.perf_counter()
    for k in range(sc.ticks):
        t = k * t_s
        omega_p = sc.omega_p_rad_per_s(t)
        dp_meas = qa.dp_pa(x[2] + plant_p.dp_noise_pa * noise[:, k, 0])
        om_meas = qa.omega_m_rad_per_s(x[3] + plant_p.omega_m_noise_rad_per_s * noise[:, k, 1])
        op_meas = q.omega_p_rad_per_s(omega_p)
        tau_ref, alpha_ref = sc.tau_m_ref_nm(t), sc.alpha_m_ref(t)
        out = ctrl.step(dp_meas, om_meas, op_meas, tau_ref, alpha_ref)
        u_p, u_m = qa.u_p_v(out.u_p_v), qa.u_m_v(out.u_m_v)
        row = trace[:, k]
        row[:, :4] = (t, tau_ref, alpha_ref, op_meas)
        row[:, 4], row[:, 5], row[:, 6] = dp_meas, om_meas, out.torque_est_nm
        row[:, 7:13] = out.x_hat
        truth = (
            omega_p,
            torque_nm(x, plants),
            *x,
            *disturbances(x, omega_p, plants),
        )  # PLANT_COLUMNS
        for c, v in enumerate((u_p, u_m, out.u_fb_v, out.u_dc_v, out.tau_ref_shaped_nm,
                               out.w_nm_s, out.u_m_wanted_v, *truth), start=13):  # fmt: skip
            row[:, c] = v
        a_cl[:, k], a_err[:, k] = out.a_closed_loop, out.a_observer_error
        x = integrate(x, u_p, u_m, omega_p, t_s, plants)
    wall_s = (time.perf_counter() - start) / batch
    return [SimResult(s, trace[i], a_cl[i], a_err[i], wall_s) for i, s in enumerate(scenarios)]


def simulate_over_bus(
    scenario: Scenario,
    sink: Sink,
    truth: RigTruthLogger | None = None,
    profile: Profile | None = None,
) -> tuple[SimResult, Outcome]:
    """``simulate`` through the runtime, for a recording with every CAN frame: the loop in
    lockstep against the virtual rig (in a thread) over python-can's in-memory bus, both
    encoding and checking their frames as over a real one. The numbers are simulate's to
    the last bit (tests/test_runtime.py); a fault ends it as the runtime's loop does.
    Both sides speak ``profile`` (the shipped layout by default), each with its own codec."""
    import can

    from rigctl.runtime.loop import ControlLoop
    from rigctl.runtime.rig_io import RigInterface
    from virtual_rig.nodes import VirtualRig

    channel = f"rigctl-sim-{id(sink)}"
    profile = shipped_profile() if profile is None else profile
    rig = VirtualRig(can.Bus(interface="virtual", channel=channel), scenario, RoleCodec(profile),
                     truth=truth)  # fmt: skip
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    done = threading.Event()
    thread = threading.Thread(target=rig.run_lockstep, args=(done.is_set,), daemon=True)
    thread.start()
    start = time.perf_counter()
    try:
        loop = ControlLoop(RigInterface(ctl_bus, RoleCodec(profile)), scenario, sink=sink,
                           lockstep=True)  # fmt: skip
        outcome = loop.run()
    finally:
        done.set()
        thread.join(10.0)
        for bus in (ctl_bus, rig.bus):
            bus.shutdown()
    wall_s = time.perf_counter() - start
    t = loop.trace
    result = assemble(scenario, t.control, np.array(rig.log.rows, dtype=float).reshape(
        -1, len(PLANT_COLUMNS)), t.a_closed_loop, t.a_observer_error, wall_s)  # fmt: skip
    return result, outcome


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
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def _percent(x: float, of: float) -> float:
    """x in % of ``of`` (a held reference has no range: then inf unless x is 0)."""
    return 100.0 * x / of if of > 0.0 else (math.inf if x > 0.0 else 0.0)


STEP_WINDOW_S = 1.0  # after a step (and after the start from rest) errors are transients
SETTLING_BAND = 0.02  # the 2 % band of the settling time, as a fraction of the step
NOISE_FLOOR_SIGMAS = 4.5  # the band's floor, in σ of the Δp sensor noise (as torque)
SETTLING_AVERAGE_TICKS = 3  # the torque averaged over 150 ms for the settling time
HIGHPASS_HZ = 2.0  # corner of the oscillation indicator: tracking lag below, ringing above
TAIL_S = 2.0  # the end of the run, where a growing oscillation would be largest


@dataclass(frozen=True)
class StepResponse:
    """One jump of the torque reference (all of it between two ticks), measured on the true
    torque against the reference as given (not a shaped one), over the hold that follows.

    overshoot: the largest excursion of τ beyond the new level, in the direction of the
    step, in % of the step's size (0 if τ never passes it), on τ tick by tick. Settling:
    the time from the step until |τ̄ - r| stays within the band until the end of the hold,
    τ̄ being τ averaged over SETTLING_AVERAGE_TICKS centred ticks; if it is outside the band
    at the hold's last tick, the hold's length, with settled false. The band is 2 % of the
    step's size, but not below NOISE_FLOOR_SIGMAS σ of the Δp sensor's noise in torque,
    σ_Δp f_c(α_M,d). Both for the same reason: the loop fed by that sensor jitters by about
    its σ (0.06-0.09 N·m for α_M 0.8-1), and a 2 % band of a small step (0.1 N·m for
    5 N·m) is left now and then by that jitter alone, long after the step has settled. A
    hold has ~100 ticks: a Gaussian jitter leaves ±3σ in one of them with a probability
    of ~25 %, ±4.5σ with ~0.1 %, so the floor is 4.5σ (measured peaks: 2.4-3.0σ in 20 s).
    The mean of 3 ticks passes a third of a 5 Hz ring: ringing shows in the overshoot
    (raw ticks) and in the high-passed error of the report, not in the settling time.
    """

    t_s: float  # the first tick with the new reference
    from_nm: float
    to_nm: float
    overshoot_percent: float
    settling_s: float
    settled: bool
    saturated_before: bool  # u_P was at its limit in the second before the step
    band_nm: float  # the settling band


def step_responses(result: SimResult) -> list[StepResponse]:
    """Every step of the scenario's torque reference, with its overshoot and settling."""
    r = result
    t, ref, tau = r.column("t_s"), r.column("tau_ref_nm"), r.column("tau_true_nm")
    alpha_ref = r.column("alpha_m_ref")
    n = SETTLING_AVERAGE_TICKS
    smooth = np.convolve(np.pad(tau, n // 2, mode="edge"), np.full(n, 1.0 / n), mode="valid")
    sat = u_p_saturated(r)
    moving = np.abs(np.diff(ref)) > 1e-9
    # a step is a change confined to one tick: the reference is constant on both sides
    alone = moving & ~np.r_[False, moving[:-1]] & ~np.r_[moving[1:], False]
    starts = np.flatnonzero(alone) + 1
    changes = np.flatnonzero(moving) + 1
    out = []
    for k0 in starts:
        later = changes[changes > k0]
        k1 = int(later[0]) if later.size else len(t)  # end of the hold
        r0, r1 = float(ref[k0 - 1]), float(ref[k0])
        size = abs(r1 - r0)
        noise = (
            NOISE_FLOOR_SIGMAS
            * r.scenario.plant.dp_noise_pa
            * f_c(float(alpha_ref[k0]), r.scenario.model)
        )
        band = max(SETTLING_BAND * size, noise)
        excursion = (tau[k0:k1] - r1) * np.sign(r1 - r0)
        outside = np.flatnonzero(np.abs(smooth[k0:k1] - r1) > band)
        settled = not outside.size or outside[-1] < k1 - k0 - 1
        last_out = int(outside[-1]) + 1 if outside.size else 0
        window = slice(max(0, k0 - round(1.0 / r.scenario.t_s_s)), k0)
        out.append(
            StepResponse(
                t_s=float(t[k0]),
                from_nm=r0,
                to_nm=r1,
                overshoot_percent=100.0 * max(0.0, float(excursion.max())) / size,
                settling_s=last_out * r.scenario.t_s_s if settled else (k1 - k0) * r.scenario.t_s_s,
                settled=bool(settled),
                saturated_before=bool(sat[window].any()),
                band_nm=band,
            )
        )
    return out


def step_floor(result: SimResult) -> np.ndarray:
    """Per tick, the torque error of a loop exact wherever it can be, given the reference
    r(k) first at tick k (the step() interface of every controller here): at tick 0 the
    error the plant's initial state sets; at the first tick of each step (step_responses)
    the step's size, since the torque there was set by commands sent before the step was
    known (a loop off before the step carries that error instead, and has it before);
    0 elsewhere. Its RMS is the floor under the whole-run and after-2-s figures."""
    t, ref = result.column("t_s"), result.column("tau_ref_nm")
    floor = np.zeros(t.size)
    floor[0] = result.column("tau_true_nm")[0] - ref[0]
    for s in step_responses(result):
        floor[np.searchsorted(t, s.t_s)] = s.from_nm - s.to_nm
    return floor


def settled_mask(result: SimResult) -> np.ndarray:
    """The ticks outside STEP_WINDOW_S after the start and after each reference step."""
    t = result.column("t_s")
    mask = t >= STEP_WINDOW_S
    for s in step_responses(result):
        mask &= ~((t >= s.t_s) & (t < s.t_s + STEP_WINDOW_S))
    return mask


def u_p_saturated(result: SimResult) -> np.ndarray:
    """Ticks whose u_P, u_FB + u_DC of eq. (32), was clipped at the servo's input limit."""
    wanted = result.column("u_fb_v") + result.column("u_dc_v")
    return np.abs(wanted) > result.scenario.model.u_p_limit_v


def u_m_saturated(result: SimResult) -> np.ndarray:
    """Ticks whose u_M of eq. (13) was clipped (α_M,d = 1 asks for exactly the limit: not
    clipped, so not counted)."""
    return np.abs(result.column("u_m_wanted_v")) > result.scenario.model.u_m_limit_v + 1e-9


def highpass(x: np.ndarray, t_s: float, corner_hz: float = HIGHPASS_HZ) -> np.ndarray:
    """First-order (RC, backward Euler) high-pass of a sampled signal:
    y(k) = a (y(k-1) + x(k) - x(k-1)), a = RC / (RC + T_s), RC = 1/(2π f_c)."""
    rc = 1.0 / (2.0 * math.pi * corner_hz)
    a = rc / (rc + t_s)
    y = np.zeros_like(x)
    for k in range(1, len(x)):
        y[k] = a * (y[k - 1] + x[k] - x[k - 1])
    return y


def report(result: SimResult, *, spectral: bool = True) -> dict[str, Any]:
    """The run's figures; every key but ``wall_time_s`` and ``realtime_factor`` is a pure
    function of the scenario (same seed, same bytes). ``spectral`` False leaves out the
    largest spectral radii of the closed loop and the observer error, the eigenvalues of
    every tick's matrices (~20 ms a paper run; a campaign's rows do without them).

    The torque error is the true torque minus the reference the scenario gives, over three
    windows: ``whole_run`` (every tick), ``torque_*_error_nm`` (after the first SETTLE_S,
    the paper's study figure) and ``settled`` (outside STEP_WINDOW_S after the start and
    after each step, see settled_mask). The oscillation indicator is the RMS of the
    torque error high-passed at HIGHPASS_HZ, over the settled window and over the last
    TAIL_S of the run (a growing oscillation shows there). ``torque_rms_step_floor*`` is
    the RMS of step_floor over the first two windows: that of a loop exact wherever one
    fed r(k) at tick k can be.
    """
    r = result
    t_s = r.scenario.t_s_s
    settled = r.column("t_s") >= SETTLE_S
    c = {name: r.column(name)[settled] for name in TRACE_COLUMNS}
    error_all = r.column("tau_true_nm") - r.column("tau_ref_nm")
    torque_err = error_all[settled]
    window = settled_mask(r)
    hp = highpass(error_all, t_s)
    tail = r.column("t_s") >= r.column("t_s")[-1] - TAIL_S
    tau_ref = r.column("tau_ref_nm")
    torque_range = float(tau_ref.max() - tau_ref.min())
    steps = step_responses(r)
    floor = step_floor(r)
    duration = r.trace.shape[0] * t_s
    rep = {
        "scenario": r.scenario.name,
        "ticks": int(r.trace.shape[0]),
        "torque_rms_error_nm": _rms(torque_err),
        "torque_max_error_nm": float(np.abs(torque_err).max(initial=0.0)),  # none if < SETTLE_S
        "torque_range_nm": torque_range,
        "torque_rms_error_percent_of_range": _percent(_rms(torque_err), torque_range),
        "torque_rms_error_whole_run_nm": _rms(error_all),
        "torque_max_error_whole_run_nm": float(np.abs(error_all).max()),
        "torque_rms_step_floor_nm": _rms(floor[settled]),
        "torque_rms_step_floor_whole_run_nm": _rms(floor),
        "torque_rms_error_settled_nm": _rms(error_all[window]),
        "torque_max_error_settled_nm": float(np.abs(error_all[window]).max(initial=0.0)),
        "torque_rms_error_settled_percent_of_range": _percent(
            _rms(error_all[window]), torque_range
        ),
        "torque_error_highpass_rms_settled_nm": _rms(hp[window]),
        "torque_error_highpass_rms_tail_nm": _rms(hp[tail]),
        "ticks_u_p_saturated": int(u_p_saturated(r).sum()),
        "ticks_u_m_saturated": int(u_m_saturated(r).sum()),
        "steps": len(steps),
        "step_overshoot_max_percent": max((s.overshoot_percent for s in steps), default=0.0),
        "step_settling_max_s": max((s.settling_s for s in steps), default=0.0),
        "step_responses": [dataclasses.asdict(s) for s in steps],
        "alpha_m_rms_error": _rms(c["alpha_m_true"] - c["alpha_m_ref"]),
        "alpha_p_rms_estimation_error": _rms(c["alpha_p_est"] - c["alpha_p_true"]),
        "alpha_m_rms_estimation_error": _rms(c["alpha_m_est"] - c["alpha_m_true"]),
        "q_u_rms_estimation_error_m3_per_s": _rms(c["q_u_est_m3_per_s"] - c["q_u_true_m3_per_s"]),
        "tau_u_rms_estimation_error_nm": _rms(c["tau_u_est_nm"] - c["tau_u_true_nm"]),
        "max_abs_alpha_p": float(np.abs(r.column("alpha_p_true")).max()),
        "min_alpha_m": float(r.column("alpha_m_true").min()),
        "max_abs_u_p_v": float(np.abs(r.column("u_p_v")).max()),
    }
    if spectral:
        rep["max_closed_loop_spectral_radius"] = float(spectral_radii(r.a_closed_loop).max())
        rep["max_observer_spectral_radius"] = float(spectral_radii(r.a_observer_error).max())
    rep["wall_time_s"] = r.wall_time_s
    rep["realtime_factor"] = duration / r.wall_time_s if r.wall_time_s > 0 else math.inf
    return rep


TIMING_KEYS = ("wall_time_s", "realtime_factor")


def report_text(result: SimResult) -> str:
    """The report without its timing keys, as JSON: a pure function of the scenario, so two
    runs of one scenario (in process, over a bus) compare byte for byte."""
    rep = report(result)
    return json.dumps({k: v for k, v in rep.items() if k not in TIMING_KEYS}, sort_keys=True)


def torque_holdable(model: RigParams, tau_nm: float, alpha_m: float, omega_p: float) -> bool:
    """Whether the torque ``tau_nm`` can be held in steady state at α_M and ω_P with the
    swashplate within 0.7 of its range and Δp within 80 % of its limit (eq. 9 + 43): the
    operating points generated cases and weight sweeps may ask for."""
    fc = f_c(alpha_m, model)
    omega_m = (tau_nm - model.coulomb_nm) / model.d_v_nm_s_per_rad
    flow = 2.0 * fc * max(omega_m, 0.0) + model.leak_m3_per_s_pa * tau_nm / fc
    pump = 2.0 * model.v_p_m3_per_rad * math.tan(0.7 * model.alpha_p_max_rad) * omega_p
    return flow <= pump and tau_nm / fc <= 0.8 * model.dp_max_pa
