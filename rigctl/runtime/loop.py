"""The control loop: read -> update -> write, on absolute deadlines or in lockstep.

Real time: tick k starts at t_k = t_0 + k·T_s on CLOCK_MONOTONIC (never "previous + T_s",
so lateness does not accumulate); until then the loop receives frames. Lockstep: tick k
starts when the rig's samples of tick k are complete (RIG_STATUS(k)); after its commands
the loop sends LOCKSTEP_SYNC(k), which advances the virtual rig by T_s.

Safety: INIT (waiting for every sensor) -> ARMED -> RUNNING -> SAFE_STOP. A fault in a
tick (a sensor without a new valid frame for ``stale_ticks`` ticks, a transducer stuck on
one value, a numerical failure of the observer or the SDRE solves, an estimate outside
the physical envelope, a bus error) ends RUNNING: the loop commands the safe values
(u_P to 0 V, swashplate neutral, ramped if configured; u_M holding the estimated
bent-axis angle). Then it either ends with the fault's exit code, or, with
``wait_rearm``, keeps ticking in SAFE_STOP (safe commands, heartbeat) until a re-arm
request finds every sensor fresh again: ARMED, a new controller from the measurements,
RUNNING from the scenario's present tick.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.codec import SYNC_HELLO
from rigctl.control.dare import DareError
from rigctl.control.registry import Controller
from rigctl.control.tick import (
    control_tick,
    rearm_estimate,
    scenario_controller,
)
from rigctl.names import ALPHA_M, CONTROL_COLUMNS, Measurements
from rigctl.params import Scenario
from rigctl.runtime.monitor import MonitorLimits, SensorMonitor
from rigctl.runtime.realtime import LOCKSTEP_SPIN_S, MAX_LOCKSTEP_SPIN_S, hold_wakeup_latency
from rigctl.runtime.rig_io import BusError, RigInterface, sensor_specs
from rigctl.runtime.safety import (
    Cause,
    SafeStop,
    SafetyFault,
    SafetyState,
    check_transition,
    numerical_error,
)
from rigctl.telemetry.record import NullSink, Sink, StateChange, TickRecord


class Histogram:
    """Durations in log-spaced bins from 1 µs to 10 s at 1 % relative width: percentiles to
    1 %, the maximum exactly, and memory that does not grow with the run."""

    EDGES_S = np.geomspace(1e-6, 10.0, 1622)  # 1.01 ** 1621 ≈ 1e7

    def __init__(self) -> None:
        self.counts = np.zeros(len(self.EDGES_S) + 1, dtype=np.int64)
        self.n = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        self.counts[np.searchsorted(self.EDGES_S, seconds)] += 1
        self.n += 1
        self.max_s = max(self.max_s, seconds)

    def percentile_s(self, q: float) -> float:
        """The upper edge of the bin holding the q-th percentile (at most the maximum)."""
        i = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n))
        return min(float(self.EDGES_S[min(i, len(self.EDGES_S) - 1)]), self.max_s)


class Trace:
    """Every computed tick's CONTROL_COLUMNS row, matrices (eq. 26's A_wd - b_wd k_w' and
    the observer's error dynamics), wake-up lateness and compute time, in arrays sized for
    the scenario and written through before the loop starts: a tick fills its row in
    place and the run allocates nothing that grows with it. (On this VM the first touch
    of a page can wait tens of ms on the hypervisor; a trace in lists took a fresh page
    every two ticks.)"""

    def __init__(self, ticks: int) -> None:
        self._control = np.full((ticks, len(CONTROL_COLUMNS)), np.nan)
        self._timing = np.full((ticks, 2), np.nan)
        self._a_closed_loop = np.full((ticks, 3, 3), np.nan)
        self._a_observer_error = np.full((ticks, 6, 6), np.nan)
        self.n = 0

    def add(self, row: tuple[float, ...], a_closed_loop: np.ndarray,
            a_observer_error: np.ndarray) -> None:  # fmt: skip
        self._control[self.n] = row
        self._a_closed_loop[self.n] = a_closed_loop
        self._a_observer_error[self.n] = a_observer_error
        self.n += 1

    def time(self, lateness_s: float, compute_s: float) -> None:
        """The last added row's wake-up lateness and compute time."""
        self._timing[self.n - 1] = (lateness_s, compute_s)

    @property
    def control(self) -> np.ndarray:
        return self._control[: self.n]

    @property
    def timing_s(self) -> np.ndarray:
        return self._timing[: self.n]

    @property
    def a_closed_loop(self) -> np.ndarray:
        return self._a_closed_loop[: self.n]

    @property
    def a_observer_error(self) -> np.ndarray:
        return self._a_observer_error[: self.n]


@dataclass
class TickStats:
    """Per-tick wake-up lateness and compute time, and deadline misses."""

    lateness: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)
    misses: int = 0

    def summary(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {"ticks": self.compute.n, "deadline_misses": self.misses}
        for name, hist in (("lateness", self.lateness), ("compute", self.compute)):
            if hist.n:
                out |= {f"{name}_p50_ms": 1e3 * hist.percentile_s(50),
                        f"{name}_p99_ms": 1e3 * hist.percentile_s(99),
                        f"{name}_max_ms": 1e3 * hist.max_s}  # fmt: skip
        return out


@dataclass(frozen=True)
class Outcome:
    exit_code: int
    message: str
    ticks: int


MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>
# the longest the loop waits for the GIL when a telemetry thread holds it (Python's
# default is 5 ms, a tenth of a 20 Hz period)
GIL_SWITCH_INTERVAL_S = 1e-4


def realtime_setup(cpu: int | None = None, priority: int = 50) -> str:
    """SCHED_FIFO, memory locking, CPU affinity, and a wake-up latency of 0 µs on every
    CPU (hold_wakeup_latency) where permitted, and a short GIL switch interval; one line
    saying what took.

    Memory is locked on fault (MCL_ONFAULT): every page the process touches stays in RAM,
    but the untouched reserve of thread stacks and allocator arenas is not made resident
    (plain MCL_CURRENT | MCL_FUTURE populates all of it: 1.8 GB with Rerun's threads).
    The warm-up touches what the loop uses before arming."""
    done, refused = [], []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        done.append(f"SCHED_FIFO {priority}")
    except OSError as exc:
        refused.append(f"SCHED_FIFO ({exc.strerror})")
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        done.append("mlockall on fault")
    else:
        refused.append(f"mlockall ({os.strerror(ctypes.get_errno())})")
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    done.append(f"GIL switch {GIL_SWITCH_INTERVAL_S * 1e6:.0f} µs")
    latency = hold_wakeup_latency()
    (refused if latency else done).append(latency or "wake-up latency 0 µs")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            done.append(f"CPU {cpu}")
        except OSError as exc:
            refused.append(f"CPU {cpu} ({exc.strerror})")
    line = "real-time: " + (", ".join(done) or "none")
    return line + (f"; not permitted: {', '.join(refused)}" if refused else "")


# the last part of each real-time period spent polling: longer than the scheduler's wake-up
# latency under load (p99 0.3-0.4 ms measured here when sleeping to the deadline)
DEFAULT_SPIN_S = 500e-6
# at most this share of a period is spun: a SCHED_FIFO thread that keeps its CPU for over
# sched_rt_runtime_us (950 ms) of a second is throttled by the kernel for the rest of it
# (at 1 kHz a 500 µs spin and 350 µs of compute did that: stalls of 25-45 ms every 1-2 s)
MAX_SPIN_SHARE = 0.1


def spin_time_s(t_s_s: float, spin_s: float = DEFAULT_SPIN_S) -> float:
    """The real-time loop's spin at the end of each period T_s: ``spin_s``, at most
    MAX_SPIN_SHARE of T_s."""
    return min(spin_s, MAX_SPIN_SHARE * t_s_s)


def loop_spin_s(t_s_s: float, lockstep: bool, spin_s: float | None = None) -> float:
    """ControlLoop's ``spin_s`` for a loop in a process of its own: ``spin_s`` or the
    mode's default (DEFAULT_SPIN_S, LOCKSTEP_SPIN_S); in real time by spin_time_s."""
    if lockstep:
        return LOCKSTEP_SPIN_S if spin_s is None else spin_s
    return spin_time_s(t_s_s, DEFAULT_SPIN_S if spin_s is None else spin_s)


# longest single wait: a stop request is honoured within it even when no frame arrives
WAIT_SLICE_S = 0.05
LOCKSTEP_HEARTBEAT_S = 0.5  # while waiting for the rig in lockstep
RESUME_GRACE_CYCLES = 2  # sensor cycles a tick late by more than a period waits for frames


class _Stopped(Exception):
    """A stop was requested while waiting (before the first tick)."""


class ControlLoop:
    """Schedules the ticks; plain objects decide: the sensor monitor (armed, stale, stuck,
    second sender), :func:`~rigctl.runtime.safety.numerical_error`, the
    :class:`~rigctl.runtime.safety.SafeStop` commands and the transition table; the tick's
    work is :func:`~rigctl.control.tick.control_tick`, as in ``rigctl sim`` and replay.

    Parameters
    ----------
    rig : RigInterface
        The bus as the controller sees it; its clock is the loop's clock, and the loop
        installs its frame hook and its sensor monitor.
    scenario : Scenario
        References, T_s [s], the ticks to run, the controller's weights, the safety
        settings (``scenario.safety``) and the rig model.
    lockstep : bool
        Tick k starts on RIG_STATUS(k) and ends with LOCKSTEP_SYNC(k), instead of on
        deadlines; no re-arm (the rig waits for our sync).
    wait_rearm : bool
        After a fault keep ticking in SAFE_STOP until ``rearm()`` is granted, instead of
        ending once u_P is at 0 V.
    keep_trace : bool
        Keep every tick's CONTROL_COLUMNS row, matrices, wake-up lateness and compute time
        in memory, in ``trace`` (a :class:`Trace`, for save_trace).
    rig_timeout_s : float
        How long [s] arming, or a lockstep tick, waits for the rig before RIG_LOST.
    sink : Sink, optional
        Gets every frame (with its tick), tick record and state change; never blocks.
    spin_s : float
        Real time: the last ``spin_s`` [s] before each deadline are spent polling the bus
        without sleeping, so the tick starts within microseconds of it (0: sleep until it).
        Lockstep: the first ``spin_s`` after each sync, while the rig computes its tick
        (at most MAX_LOCKSTEP_SPIN_S), if the rig's last answer came within it: in a slow
        guest or on a crowded machine a spin only takes the CPU the rig needs. Only for a
        process of its own: a spinning thread holds the GIL that a rig in it needs.
    controller : Controller, optional
        Instead of the scenario's (rigctl.control.registry): e.g. a jog's sequence player
        (rigctl.control.jog); not with ``wait_rearm``.
    dp_abort_pa : float
        A measured |Δp| [Pa] beyond it is a DP_LIMIT safe stop (default: none).

    Raises
    ------
    ValueError
        A ``rig_timeout_s`` that is not finite and > 0; a ``controller`` with ``wait_rearm``.

    Notes
    -----
    Start-up (the arming handshake, README "Safety"): a warm-up step of a throwaway
    controller copy pays the cold Riccati solves and first-call costs; then the backlog is
    discarded unchecked (RigInterface.discard_backlog), and INIT -> ARMED only once every
    sensor has delivered ``arm_cycles`` frames in a row on its DBC cycle. t_0 is placed half
    a sensor cycle after the newest sample, so each tick wakes between two sensor frames.
    Lockstep arms when the rig has answered SYNC_HELLO with tick 0's samples.

    Each tick: wait for the deadline (receiving frames), drain the queue, honour a stop
    request, then read -> update -> write. Any exception in a tick or in the warm-up becomes
    a cause with its exit code and the safe values on the bus, once per tick.
    """

    def __init__(
        self,
        rig: RigInterface,
        scenario: Scenario,
        *,
        lockstep: bool = False,
        wait_rearm: bool = False,
        keep_trace: bool = True,
        rig_timeout_s: float = 10.0,
        sink: Sink | None = None,
        spin_s: float = 0.0,
        controller: Controller | None = None,
        dp_abort_pa: float = math.inf,
    ) -> None:
        if controller is not None and wait_rearm:
            raise ValueError("a given controller cannot be re-armed (it is not the scenario's)")
        if not (math.isfinite(rig_timeout_s) and rig_timeout_s > 0.0):
            raise ValueError(f"rig timeout {rig_timeout_s!r} s: must be finite and > 0")
        if lockstep and not (0.0 <= spin_s <= MAX_LOCKSTEP_SPIN_S):
            raise ValueError(f"spin {spin_s!r} s: must be in [0, {MAX_LOCKSTEP_SPIN_S:g}] s")
        if not lockstep and not (0.0 <= spin_s < scenario.t_s_s):
            raise ValueError(f"spin {spin_s!r} s: must be >= 0 and below T_s {scenario.t_s_s} s")
        self.spin_s = spin_s
        self._spin_pays = True  # lockstep: the rig's last answer came within spin_s
        self.rig = rig
        self.scenario = scenario
        self.lockstep = lockstep
        self.wait_rearm = wait_rearm and not lockstep  # a lockstep rig waits for our sync
        self.keep_trace = keep_trace  # the per-tick trace in memory, for save_trace
        self.rig_timeout_s = rig_timeout_s
        self.clock = rig.clock  # one clock: the rig interface's, that times the frames
        self.sink: Sink = NullSink() if sink is None else sink
        rig.on_frame = self._frame
        self._frame_tick = 0  # the tick the frames now received or sent belong to
        self.monitor = SensorMonitor(
            sensor_specs(rig.codec), MonitorLimits.of(scenario.t_s_s, scenario.safety)
        )
        rig.monitor = self.monitor
        self.controller = scenario_controller(scenario) if controller is None else controller
        self.dp_abort_pa = dp_abort_pa
        self.state = SafetyState.INIT
        self.cause = Cause.NONE
        self.stats = TickStats()
        self.trace = Trace(scenario.ticks if keep_trace else 0)
        self.transitions: list[StateChange] = []
        self.quantisers = rig.codec.quantisers()  # the commands as the profile's frames hold them
        self.safe_stop = SafeStop(scenario.safety.safe_ramp_u_p_v_per_s, scenario.t_s_s,
                                  scenario.model.k_m_per_v, scenario.alpha_m_ref(0.0),
                                  self.quantisers.u_m_v)  # fmt: skip
        # what failed on the way to the safe state (a bus that refused the safe frames, a
        # telemetry sink that raised): reported in the outcome, never raised
        self.safe_path_errors: list[str] = []

    # ----------------------------------------------------------------- public

    def run(
        self, stop: Callable[[], bool] = lambda: False, rearm: Callable[[], bool] = lambda: False
    ) -> Outcome:
        """Run the scenario to its end, a stop request or a fault, with the safe values
        on the bus last.

        Parameters
        ----------
        stop : callable() -> bool
            Asked while waiting and before each tick's commands; True ends the run
            (safe values first).
        rearm : callable() -> bool
            Asked in SAFE_STOP (with ``wait_rearm``) whether an operator requested a
            re-arm; it is granted when every sensor is fresh again.

        Returns
        -------
        Outcome
            The exit code (0, or the fault's :class:`~rigctl.runtime.safety.Cause`), a
            message and the ticks run. ``state``, ``cause``, ``transitions``, ``stats``
            and the trace rows are left for the caller to read.

        Notes
        -----
        Never raises for a failure in a tick: every exception ends in the safe state,
        as its cause (INTERNAL for a defect of rigctl); what failed on the way there is
        in ``safe_path_errors``.
        """
        sc = self.scenario
        try:
            self._warm_up()
            # a full collection traverses every object the libraries made (~160 000, 40 ms
            # on this machine), in whichever thread allocates: once here, then frozen, so
            # later collections see only what the run makes
            gc.collect()
            gc.freeze()
            t0 = self._arm(stop)
        except _Stopped:
            return self._finish(Cause.NONE, "stopped on request before arming", 0)
        except (SafetyFault, BusError) as exc:
            fault = as_fault(exc)
            return self._finish(fault.cause, f"no start: {fault}", 0)
        self._set_state(SafetyState.ARMED, "every sensor on cycle", 0)
        self._set_state(SafetyState.RUNNING, "scenario start", 0)
        for k in range(sc.ticks):
            self._frame_tick = k
            try:
                wake, lateness = self._await_tick(k, t0, stop)
                if stop():
                    return self._finish(Cause.NONE, "stopped on request", k)
                wall = time.time()
                if self.state == SafetyState.RUNNING:
                    record = self._tick(k, wake)
                else:
                    record = self._safe_tick(k, wake, rearm)
                done = self.clock()
                self.stats.compute.add(done - wake)
                if not self.lockstep and done > t0 + (k + 1) * sc.t_s_s:
                    self.stats.misses += 1
                if record is not None:  # SAFE_STOP ticks compute nothing to record
                    self.sink.tick(record(wall, lateness, done - wake))
                    if self.keep_trace:
                        self.trace.time(lateness, done - wake)
            except Exception as exc:  # every failure ends in the safe state
                fault = as_fault(exc)
                self._enter_safe_stop(fault, k)
                if self._leave_after_fault():
                    return self._finish(fault.cause, f"{fault.cause.name} at tick {k}: {fault}", k)
                continue
            if self.state == SafetyState.SAFE_STOP and self._leave_after_fault():
                return self._finish(self.cause, f"{self.cause.name}: safe values reached", k)
        return self._finish(self.cause, "scenario complete", sc.ticks)

    def save_trace(self, path: str) -> None:
        t = self.trace
        np.savez(path, control=t.control, columns=np.array(CONTROL_COLUMNS),
                 timing_s=t.timing_s,  # lateness, compute
                 a_closed_loop=t.a_closed_loop, a_observer_error=t.a_observer_error)  # fmt: skip

    # ----------------------------------------------------------------- one tick

    def _warm_up(self) -> None:
        """One step of a throwaway copy at the scenario's start: the cold Riccati solves
        and first-call costs (library loading, page faults under mlockall) happen before
        arming. A configuration the laws cannot solve fails here, as NUMERICAL."""
        sc = self.scenario
        try:
            tick = control_tick(copy.deepcopy(self.controller), sc, 0,
                                Measurements(0.0, 0.0, sc.omega_p_rad_per_s(0.0)),
                                self.quantisers)  # fmt: skip
            _ = tick.u_p_sent_v, tick.u_m_sent_v  # the quantisers' first calls, too
        except CONTROLLER_ERRORS as exc:
            raise SafetyFault(Cause.NUMERICAL, f"warm-up step failed: {exc}") from exc

    def _await_tick(self, k: int, t0: float, stop: Callable[[], bool]) -> tuple[float, float]:
        """Until tick k may start, then everything queued; returns (wake time, lateness)."""
        if self.lockstep:
            self._await_rig_tick(k, stop)
            return self.clock(), 0.0
        deadline = t0 + k * self.scenario.t_s_s
        self.rig.poll(until_s=deadline, done=stop, spin_s=self.spin_s)
        wake = self.clock()
        lateness = wake - deadline
        self.stats.lateness.add(lateness)
        if lateness > self.scenario.t_s_s and not self.monitor.fresh(wake):
            # we stalled for more than a period, and may not have been alone (a VM or the
            # whole machine paused): a rig that resumed with us has its first frames on the
            # way. Two sensor cycles for them, before staleness is judged.
            cycle_s = min(spec.cycle_s for spec in self.monitor.sensors.values())
            self.rig.poll(until_s=wake + RESUME_GRACE_CYCLES * cycle_s,
                          done=lambda: stop() or self.monitor.fresh(self.clock()))  # fmt: skip
            wake = self.clock()
        return wake, lateness

    def _tick(
        self, k: int, now: float, measured: Measurements | None = None
    ) -> Callable[[float, float, float], TickRecord]:
        """Read -> update -> write; returns the tick's telemetry record, less its timing."""
        sc = self.scenario
        if measured is None:
            measured = self._read(now)
        try:
            tick = control_tick(self.controller, sc, k, measured, self.quantisers)
        except CONTROLLER_ERRORS as exc:
            raise SafetyFault(Cause.NUMERICAL, f"controller failed: {exc}") from exc
        out = tick.output
        error = numerical_error(out, sc.model)
        if error is not None:
            raise SafetyFault(Cause.NUMERICAL, error)
        self.safe_stop.plausible(float(out.x_hat[ALPHA_M]))
        self.rig.write(out.u_p_v, out.u_m_v)
        self.rig.heartbeat(self.state, Cause.NONE, k)
        if self.lockstep:
            self.rig.sync(k)
        self.safe_stop.sent(tick.u_p_sent_v)  # what went on the bus, as the DBC quantised it
        if self.keep_trace:
            self.trace.add(tick.row(), out.a_closed_loop, out.a_observer_error)
        return lambda wall, lateness, compute: TickRecord(tick, wall, lateness, compute,
                                                          self.state)  # fmt: skip

    def _read(self, now: float) -> Measurements:
        """The newest valid samples; SafetyFault from the monitor, or for a |Δp| beyond
        the abort limit."""
        measured = Measurements(*self.monitor.check(now, by_ticks=self.lockstep))
        if abs(measured.dp_pa) > self.dp_abort_pa:
            dp_mpa, limit_mpa = 1e-6 * abs(measured.dp_pa), 1e-6 * self.dp_abort_pa
            raise SafetyFault(Cause.DP_LIMIT, f"|Δp| {dp_mpa:.2f} MPa beyond the abort limit "
                                              f"{limit_mpa:.2f} MPa")  # fmt: skip
        return measured

    # ----------------------------------------------------------------- safe stop

    def _leave_after_fault(self) -> bool:
        """Without re-arm, the loop ends once u_P is at 0 V; in lockstep at once (the rig
        advances only on our sync)."""
        return not self.wait_rearm and (self.safe_stop.at_zero or self.lockstep)

    def _enter_safe_stop(self, fault: SafetyFault, k: int) -> None:
        if self.state != SafetyState.SAFE_STOP:
            self.cause = fault.cause
            self._set_state(SafetyState.SAFE_STOP, f"{fault.cause.name}: {fault}", k)
        self._send_safe(k)

    def _send_safe(self, k: int) -> None:
        """The safe commands and a heartbeat, once per tick (again only to reach 0 V)."""
        commands = self.safe_stop.commands(k)
        if commands is None:
            return
        u_p, u_m = commands
        try:
            self.rig.write(u_p, u_m)
            self.rig.heartbeat(self.state, self.cause, k)
        except Exception as exc:  # the safe path must not raise: the amplifiers' alive
            self.safe_path_errors.append(f"tick {k}: {exc}")  # timeout is the last resort

    def _safe_tick(
        self, k: int, now: float, rearm: Callable[[], bool]
    ) -> Callable[[float, float, float], TickRecord] | None:
        """SAFE_STOP: safe values and heartbeat each tick; re-arm when asked and the
        sensors are fresh again."""
        if rearm():
            try:
                measured = self._read(now)
            except SafetyFault as exc:
                self._set_state(SafetyState.SAFE_STOP, f"re-arm refused: {exc}", k)
            else:
                self._rearm(k, measured)
                return self._tick(k, now, measured)
        else:
            with contextlib.suppress(SafetyFault):  # keep the staleness bookkeeping current
                self._read(now)
        self._send_safe(k)
        return None

    def _rearm(self, k: int, measured: Measurements) -> None:
        """A new controller from the measurements, at the scenario's present reference."""
        x_hat0 = rearm_estimate(self.safe_stop.alpha_m, measured)
        self.controller = scenario_controller(self.scenario, k, x_hat0)
        self.cause = Cause.NONE
        self._set_state(SafetyState.ARMED, "re-arm requested, sensors fresh", k)
        self._set_state(SafetyState.RUNNING, "re-armed", k)

    # ----------------------------------------------------------------- waiting

    def _arm(self, stop: Callable[[], bool]) -> float:
        """The arming handshake; returns t_0. Raises SafetyFault(RIG_LOST) naming what is
        missing after ``rig_timeout_s``, or _Stopped."""
        give_up = self.clock() + self.rig_timeout_s
        if self.lockstep:

            def armed() -> bool:
                heard = all(name in self.monitor.samples for name in self.monitor.sensors)
                return heard and self.rig.rig_tick == 0
        else:
            self.rig.discard_backlog()  # what queued up before the warm-up...
            self.monitor.forget()  # ...proves nothing about now

            def armed() -> bool:
                return self.monitor.arming_status(self.clock()) is None

        while not armed():
            if stop():
                raise _Stopped
            if self.clock() >= give_up:
                why = self.monitor.arming_status(self.clock()) or "no RIG_STATUS of tick 0"
                raise SafetyFault(Cause.RIG_LOST, f"not armed within {self.rig_timeout_s:g} s: "
                                  f"{why}")  # fmt: skip
            if self.lockstep:
                self.rig.sync(SYNC_HELLO)
            self.rig.poll(until_s=min(give_up, self.clock() + WAIT_SLICE_S),
                          done=lambda: stop() or armed())  # fmt: skip
        if self.lockstep:
            return self.clock()
        cycle_s = min(spec.cycle_s for spec in self.monitor.sensors.values())
        return self.monitor.newest_s() + 0.5 * cycle_s

    def _await_rig_tick(self, k: int, stop: Callable[[], bool]) -> None:
        """Lockstep: until RIG_STATUS(k) or a stop request; a heartbeat each 0.5 s meanwhile
        shows we are alive and finds a bus that has gone away."""
        synced = self.clock()
        if self.spin_s > 0.0 and self._spin_pays:
            self.rig.poll(until_s=synced + self.spin_s, spin_s=self.spin_s,
                          done=lambda: stop() or self.rig.rig_tick == k)  # fmt: skip
        give_up = self.clock() + self.rig_timeout_s
        next_heartbeat = self.clock() + LOCKSTEP_HEARTBEAT_S
        while self.rig.rig_tick != k and not stop():
            if self.clock() >= give_up:
                raise SafetyFault(
                    Cause.RIG_LOST, f"no samples of tick {k} within {self.rig_timeout_s:g} s"
                )
            self.rig.poll(until_s=min(give_up, self.clock() + WAIT_SLICE_S),
                          done=lambda: stop() or self.rig.rig_tick == k)  # fmt: skip
            if self.rig.rig_tick != k and self.clock() >= next_heartbeat:
                self.rig.heartbeat(self.state, self.cause, k)
                next_heartbeat += LOCKSTEP_HEARTBEAT_S
        self._spin_pays = self.clock() - synced <= self.spin_s

    # ----------------------------------------------------------------- state

    def _frame(self, direction: str, msg: can.Message) -> None:
        """The rig interface's frame hook: to the sink, with the tick it belongs to."""
        self.sink.frame(direction, msg, self._frame_tick)

    def _set_state(self, new: SafetyState, cause: str, tick: int) -> None:
        check_transition(self.state, new)
        change = StateChange(tick, time.time(), self.state, new, cause)
        self.transitions.append(change)
        self.state = new
        try:
            self.sink.state(change)
        except Exception as exc:  # telemetry must not stand between us and the safe state
            self.safe_path_errors.append(f"tick {tick}: telemetry: {exc}")

    def _finish(self, cause: Cause, message: str, ticks: int) -> Outcome:
        """Safe values on the bus, then the outcome; the exit code is the cause."""
        self._frame_tick = ticks
        if self.cause == Cause.NONE:
            self.cause = cause  # the last heartbeat says why the loop ended
        if self.state != SafetyState.SAFE_STOP:
            self._set_state(SafetyState.SAFE_STOP, message, ticks)
        self.safe_stop.release()
        self._send_safe(ticks)
        if self.safe_path_errors:
            message += f" (on the way: {self.safe_path_errors[-1]})"
        return Outcome(int(cause), message, ticks)


# what the laws raise on a configuration or an input they cannot solve
CONTROLLER_ERRORS = (DareError, np.linalg.LinAlgError, ArithmeticError, ValueError)


def as_fault(exc: Exception) -> SafetyFault:
    """A tick's failure as a cause: its own, BUS_ERROR for the bus, or INTERNAL for a
    defect of rigctl."""
    if isinstance(exc, SafetyFault):
        return exc
    if isinstance(exc, BusError):
        return SafetyFault(Cause.BUS_ERROR, str(exc))
    return SafetyFault(Cause.INTERNAL, f"internal error: {type(exc).__name__}: {exc}")
