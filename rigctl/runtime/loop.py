"""The control loop: read -> update -> write, on absolute deadlines or in lockstep.

Real time: tick k starts at t_k = t_0 + k·T_s on CLOCK_MONOTONIC (never "previous + T_s",
so lateness does not accumulate); until then the loop receives frames. Lockstep: tick k
starts when the rig's samples of tick k are complete (RIG_STATUS(k)); after its commands
the loop sends LOCKSTEP_SYNC(k), which advances the virtual rig by T_s.

Safety (this issue's part): a sensor without a new valid frame for ``stale_ticks`` ticks
means the rig is lost: the loop commands the safe values (u_P = 0 V: swashplate to
neutral; u_M holding the estimated bent-axis angle) and ends with exit code 3.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import enum
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.codec import SYNC_HELLO, U_M_SIGNAL, U_P_SIGNAL, quantiser
from rigctl.control.controller import HstController
from rigctl.params import Scenario
from rigctl.runtime.rig_io import SENSORS, RigInterface
from rigctl.sim import CONTROL_COLUMNS, control_row
from rigctl.telemetry.record import StateChange, TickRecord

EXIT_OK, EXIT_RIG_LOST = 0, 3


class SafetyState(enum.IntEnum):
    """As in the heartbeat frame's HB_STATE."""

    INIT = 0
    ARMED = 1
    RUNNING = 2
    SAFE_STOP = 3
    FAULT = 4


class RigLost(RuntimeError):
    """The rig's samples stopped coming."""


@dataclass
class TickStats:
    """Per-tick wake-up lateness and compute time (seconds), and deadline misses."""

    lateness_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    misses: int = 0

    def summary(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {"ticks": len(self.compute_s), "deadline_misses": self.misses}
        for name, values in (("lateness", self.lateness_s), ("compute", self.compute_s)):
            if values:
                ms = 1e3 * np.asarray(values)
                out |= {f"{name}_p50_ms": float(np.percentile(ms, 50)),
                        f"{name}_p99_ms": float(np.percentile(ms, 99)),
                        f"{name}_max_ms": float(ms.max())}  # fmt: skip
        return out


@dataclass(frozen=True)
class Outcome:
    exit_code: int
    message: str
    ticks: int


def realtime_setup(cpu: int | None = None, priority: int = 50) -> str:
    """SCHED_FIFO, mlockall and CPU affinity where permitted; one line saying what took."""
    done, refused = [], []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        done.append(f"SCHED_FIFO {priority}")
    except OSError as exc:
        refused.append(f"SCHED_FIFO ({exc.strerror})")
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(1 | 2) == 0:  # MCL_CURRENT | MCL_FUTURE: no page faults in the loop
        done.append("mlockall")
    else:
        refused.append(f"mlockall ({os.strerror(ctypes.get_errno())})")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            done.append(f"CPU {cpu}")
        except OSError as exc:
            refused.append(f"CPU {cpu} ({exc.strerror})")
    line = "real-time: " + (", ".join(done) or "none")
    return line + (f"; not permitted: {', '.join(refused)}" if refused else "")


class ControlLoop:
    def __init__(
        self,
        rig: RigInterface,
        scenario: Scenario,
        *,
        lockstep: bool = False,
        stale_ticks: int = 2,
        rig_timeout_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rig = rig
        self.scenario = scenario
        self.lockstep = lockstep
        self.stale_ticks = stale_ticks
        self.rig_timeout_s = rig_timeout_s
        self.clock = clock
        self.controller = HstController(
            scenario.model, scenario.controller, scenario.t_s_s, scenario.alpha_m_ref(0.0)
        )
        self._q_u_p, self._q_u_m = quantiser(U_P_SIGNAL), quantiser(U_M_SIGNAL)
        self.state = SafetyState.INIT
        self.stats = TickStats()
        self.rows: list[tuple[float, ...]] = []
        self.a_closed_loop: list[np.ndarray] = []
        self.a_observer_error: list[np.ndarray] = []
        self._fresh: dict[str, float] = {}  # sensor -> reception time seen at the last tick
        self._missed: dict[str, int] = dict.fromkeys(SENSORS, 0)

    # ----------------------------------------------------------------- public

    def run(self, stop: Callable[[], bool] = lambda: False) -> Outcome:
        sc = self.scenario
        k = 0
        try:
            self._await_first_samples()
            self._warm_up()
            self._set_state(SafetyState.RUNNING, "samples from every sensor", 0)
            t0 = self.clock()
            for k in range(sc.ticks):
                if stop():
                    return self._stop(EXIT_OK, "stopped on request", k)
                if self.lockstep:
                    self._await_rig_tick(k)
                    wake, lateness = self.clock(), 0.0
                else:
                    deadline = t0 + k * sc.t_s_s
                    self.rig.poll(until_s=deadline)
                    wake = self.clock()
                    lateness = wake - deadline
                    self.stats.lateness_s.append(lateness)
                wall = time.time()
                record = self._tick(k, wake)
                done = self.clock()
                self.stats.compute_s.append(done - wake)
                if not self.lockstep and done > t0 + (k + 1) * sc.t_s_s:
                    self.stats.misses += 1
                self.rig.sink.tick(record(wall, lateness, done - wake))
            return self._stop(EXIT_OK, "scenario complete", sc.ticks)
        except RigLost as exc:
            return self._stop(EXIT_RIG_LOST, f"rig lost at tick {k}: {exc}", k)

    def save_trace(self, path: str) -> None:
        np.savez(
            path,
            control=np.array(self.rows, dtype=float).reshape(-1, len(CONTROL_COLUMNS)),
            columns=np.array(CONTROL_COLUMNS),
            a_closed_loop=np.array(self.a_closed_loop).reshape(-1, 3, 3),
            a_observer_error=np.array(self.a_observer_error).reshape(-1, 6, 6),
        )

    # ----------------------------------------------------------------- one tick

    def _warm_up(self) -> None:
        """One step of a throwaway copy on the first samples: the cold Riccati solves and
        first-call costs (library loading, page faults under mlockall) happen before t_0."""
        s = self.rig.samples
        copy.deepcopy(self.controller).step(
            s["DP_SENSOR"].value, s["OMEGA_M_SENSOR"].value, s["PUMP_DRIVE_SPEED"].value,
            self.scenario.tau_m_ref_nm(0.0), self.scenario.alpha_m_ref(0.0),
        )  # fmt: skip

    def _tick(self, k: int, now: float) -> Callable[[float, float, float], TickRecord]:
        """Read -> update -> write; returns the tick's telemetry record, less its timing."""
        sc = self.scenario
        measured = self._read(now)  # (ω_P, Δp, ω_M)
        t = k * sc.t_s_s
        tau_ref, alpha_ref = sc.tau_m_ref_nm(t), sc.alpha_m_ref(t)
        out = self.controller.step(measured[1], measured[2], measured[0], tau_ref, alpha_ref)
        self.rig.write(out.u_p_v, out.u_m_v)
        self.rig.heartbeat(self.state, 0, k)
        if self.lockstep:
            self.rig.sync(k)
        # what went on the bus: the commands as the DBC quantised them
        u_p, u_m = self._q_u_p(out.u_p_v), self._q_u_m(out.u_m_v)
        self.rows.append(control_row(t, tau_ref, alpha_ref, measured, out, u_p, u_m))
        self.a_closed_loop.append(out.a_closed_loop)
        self.a_observer_error.append(out.a_observer_error)
        return lambda wall, lateness, compute: TickRecord(
            k, t, wall, tau_ref, alpha_ref, *measured, out, u_p, u_m, lateness, compute,
            self.state,
        )  # fmt: skip

    def _read(self, now: float) -> tuple[float, float, float]:
        """The newest valid sample of each sensor; a sensor without a new frame for
        ``stale_ticks`` ticks raises RigLost."""
        samples = self.rig.samples
        for name in SENSORS:
            received = samples[name].received_s
            self._missed[name] = self._missed[name] + 1 if received == self._fresh.get(name) else 0
            self._fresh[name] = received
            if self._missed[name] >= self.stale_ticks:
                raise RigLost(
                    f"{name} (0x{self.rig.codec.frame_id(name):03X}) without a new valid "
                    f"frame for {self._missed[name]} ticks, the last "
                    f"{1e3 * (now - received):.0f} ms ago"
                )
        return (samples["PUMP_DRIVE_SPEED"].value, samples["DP_SENSOR"].value,
                samples["OMEGA_M_SENSOR"].value)  # fmt: skip

    # ----------------------------------------------------------------- waiting

    def _await_first_samples(self) -> None:
        """Until every sensor has been heard (lockstep: asking for tick 0's samples)."""
        give_up = self.clock() + self.rig_timeout_s

        def complete() -> bool:
            heard = all(name in self.rig.samples for name in SENSORS)
            return heard and (self.rig.rig_tick == 0 if self.lockstep else True)

        while True:
            if self.lockstep:
                self.rig.sync(SYNC_HELLO)
            self.rig.poll(until_s=min(give_up, self.clock() + 0.5), done=complete)
            if complete():
                return
            if self.clock() >= give_up:
                missing = sorted(set(SENSORS) - set(self.rig.samples)) or ["RIG_STATUS"]
                raise RigLost(f"no frames from {', '.join(missing)} within {self.rig_timeout_s} s")

    def _await_rig_tick(self, k: int) -> None:
        give_up = self.clock() + self.rig_timeout_s
        while self.rig.rig_tick != k:
            if self.clock() >= give_up:
                raise RigLost(f"no samples of tick {k} within {self.rig_timeout_s} s")
            self.rig.poll(until_s=give_up, done=lambda: self.rig.rig_tick == k)

    # ----------------------------------------------------------------- stopping

    def safe_commands(self) -> tuple[float, float]:
        """u_P = 0 V (swashplate to neutral), u_M holding the estimated bent-axis angle."""
        return 0.0, float(self.controller.observer.x_hat[1]) / self.scenario.model.k_m_per_v

    def _set_state(self, new: SafetyState, cause: str, tick: int) -> None:
        self.rig.sink.state(StateChange(tick, time.time(), self.state, new, cause))
        self.state = new

    def _stop(self, code: int, message: str, ticks: int) -> Outcome:
        self._set_state(SafetyState.SAFE_STOP, message, ticks)
        u_p, u_m = self.safe_commands()
        self.rig.write(u_p, u_m)
        self.rig.heartbeat(self.state, code, ticks)
        return Outcome(code, message, ticks)
