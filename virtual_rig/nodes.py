"""The rig's nodes on the bus: sensors, pump drive and servo amplifiers around the plant.

Real time: the plant advances on absolute 10 ms deadlines; the Δp and ω_M transducers
and the pump drive publish every 10 ms (their DBC cycle time); the servo amplifiers take
the newest valid command and, with none for AliveTimeoutMs (100 ms), fall back: the pump
valve to 0 V (swashplate to neutral), the motor valve holds its last command.

Lockstep: the controller's LOCKSTEP_SYNC(k) frame, sent after its tick-k commands,
advances the plant by one T_s; the rig then publishes the tick-(k+1) samples. A sync with
the tick index ``SYNC_HELLO`` asks for the present samples again (the controller's start).
The samples are drawn exactly as in ``rigctl.sim.simulate``, so the numbers agree.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can
import numpy as np

from drivers.codec import SYNC_HELLO, Frame, FrameCodec, FrameError
from rigctl.params import Fault, Scenario
from rigctl.sim import PLANT_COLUMNS, plant_row
from virtual_rig.faults import FaultInjector
from virtual_rig.plant import HstPlant, initial_plant_state

if TYPE_CHECKING:
    from rigctl.telemetry.rerun_sink import RigTruthLogger

log = logging.getLogger("virtual_rig")

PLANT_STEP_S = 0.01  # the sensors' cycle time in the DBC


@dataclass
class ServoAmplifier:
    """Newest valid command, with the amplifier's fallback after its alive timeout."""

    signal: str
    timeout_s: float
    hold_on_timeout: bool  # True: keep the last command; False: go to 0 V
    command_v: float = 0.0
    last_valid_s: float = -math.inf
    timed_out: bool = True

    def accept(self, frame: Frame, now_s: float) -> None:
        self.command_v = frame.values[self.signal]
        self.last_valid_s = now_s
        self.timed_out = False

    def output(self, now_s: float) -> float:
        if now_s - self.last_valid_s > self.timeout_s:
            if not self.timed_out:
                log.warning("%s: no valid command for %.0f ms, fallback", self.signal,
                            1e3 * self.timeout_s)  # fmt: skip
            self.timed_out = True
            if not self.hold_on_timeout:
                self.command_v = 0.0
        return self.command_v


@dataclass
class RigLog:
    """PLANT_COLUMNS per controller tick (from the heartbeat or the sync), for reports, and
    once per tick to the Rerun truth logger if there is one."""

    t_s_s: float
    truth: RigTruthLogger | None = None
    ticks: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)

    def record(self, tick: int, row: tuple[float, ...]) -> None:
        if self.truth is not None and (not self.ticks or self.ticks[-1] != tick):
            self.truth.log(tick, tick * self.t_s_s, dict(zip(PLANT_COLUMNS, row, strict=True)))
        self.ticks.append(tick)
        self.rows.append(row)

    def torque_rms_error_nm(self, scenario: Scenario, settle_s: float = 2.0) -> float:
        """RMS of true minus reference torque over the logged ticks after ``settle_s``."""
        ticks = np.array(self.ticks)
        keep = ticks * scenario.t_s_s >= settle_s
        if not keep.any():
            return math.nan
        torque = np.array(self.rows)[keep, PLANT_COLUMNS.index("tau_true_nm")]
        ref = np.array([scenario.tau_m_ref_nm(k * scenario.t_s_s) for k in ticks[keep]])
        return float(np.sqrt(np.mean((torque - ref) ** 2)))

    def save(self, path: str) -> None:
        rows = np.array(self.rows, dtype=float).reshape(-1, len(PLANT_COLUMNS))
        np.savez(path, ticks=np.array(self.ticks, dtype=np.int64), plant=rows,
                 columns=np.array(PLANT_COLUMNS))  # fmt: skip


class VirtualRig:
    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        codec: FrameCodec | None = None,
        faults: tuple[Fault, ...] = (),
        set_link: Callable[[bool], None] | None = None,
        truth: RigTruthLogger | None = None,
    ):
        self.bus = bus
        self.scenario = scenario
        self.codec = FrameCodec() if codec is None else codec
        self.faults = FaultInjector(
            bus, self.codec, scenario.faults + faults, set_link or (lambda up: None)
        )
        self.plant = HstPlant(
            scenario.plant, initial_plant_state(scenario.alpha_m_ref(0.0)), seed=scenario.seed
        )
        timeout_s = self._alive_timeout_s("SERVO_P_CMD")
        self.servo_p = ServoAmplifier("U_P_V", timeout_s, hold_on_timeout=False)
        self.servo_m = ServoAmplifier("U_M_V", self._alive_timeout_s("SERVO_M_CMD"), True)
        # The motor amplifier starts at the command that holds the initial angle.
        self.servo_m.command_v = scenario.alpha_m_ref(0.0) / scenario.plant.k_m_per_v
        self.log = RigLog(scenario.t_s_s, truth)
        self.frame_errors = 0
        self._samples: tuple[float, float, float] | None = None

    def _alive_timeout_s(self, name: str) -> float:
        msg = self.codec.db.get_message_by_name(name)
        return 1e-3 * float(msg.dbc.attributes["AliveTimeoutMs"].value)

    # ----------------------------------------------------------------- frames

    def _publish(self, omega_p: float, now_s: float, draw: bool = True) -> None:
        """The three sensor frames (through the fault injector at the rig's time ``now_s``);
        ``draw`` takes a new noisy sample, else resends the last one."""
        if draw or self._samples is None:
            dp, om = self.plant.measure()
            self._samples = (dp, om, omega_p)
        dp, om, op = self._samples
        for name, signal, value in (
            ("DP_SENSOR", "DP_PA", dp),
            ("OMEGA_M_SENSOR", "OMEGA_M_RAD_PER_S", om),
            ("PUMP_DRIVE_SPEED", "OMEGA_P_RAD_PER_S", op),
        ):
            self.faults.send_sample(name, {signal: value}, now_s)

    def _status(self, tick: int) -> None:
        neutral = self.servo_p.timed_out
        self.faults.send(self.codec.encode("RIG_STATUS", {
            "RIG_VALVES_NEUTRAL": float(neutral), "RIG_FAULT_ACTIVE": 0.0, "RIG_TICK": tick,
        }))  # fmt: skip

    def _handle(self, msg: can.Message, now_s: float) -> Frame | None:
        """Servo commands go to their amplifiers; other valid frames are returned."""
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            if msg.arbitration_id in (self.codec.frame_id("SERVO_P_CMD"),
                                      self.codec.frame_id("SERVO_M_CMD")):  # fmt: skip
                self.frame_errors += 1
                log.warning("%s", exc)
            return None
        if frame.name == "SERVO_P_CMD":
            self.servo_p.accept(frame, now_s)
        elif frame.name == "SERVO_M_CMD":
            self.servo_m.accept(frame, now_s)
        else:
            return frame
        return None

    # ----------------------------------------------------------------- modes

    def run_realtime(self, duration_s: float | None = None, stop=lambda: False) -> None:
        """Advance on absolute deadlines t_j = t_0 + j·10 ms until ``stop()`` or the end."""
        sc = self.scenario
        t0 = time.monotonic()
        j = 0
        omega_p = sc.omega_p_rad_per_s(0.0)
        self._publish(omega_p, 0.0)
        while not stop() and (duration_s is None or j * PLANT_STEP_S < duration_s):
            deadline = t0 + (j + 1) * PLANT_STEP_S
            while (remaining := deadline - time.monotonic()) > 0:
                msg = self.bus.recv(timeout=remaining)
                if msg is not None:
                    frame = self._handle(msg, time.monotonic() - t0)
                    if frame is not None and frame.name == "RIGCTL_HEARTBEAT":
                        self.log.record(
                            int(frame.values["HB_TICK"]), plant_row(self.plant, omega_p)
                        )
            now = time.monotonic() - t0
            u_p, u_m = self.servo_p.output(now), self.servo_m.output(now)
            self.plant.step(u_p, u_m, omega_p, PLANT_STEP_S)
            j += 1
            omega_p = sc.omega_p_rad_per_s(j * PLANT_STEP_S)
            self.faults.tick(j * PLANT_STEP_S)
            self._publish(omega_p, j * PLANT_STEP_S)
            if j % 10 == 0:
                self._status(j)

    def run_lockstep(self, stop=lambda: False, timeout_s: float = 60.0) -> None:
        """One T_s per LOCKSTEP_SYNC, until the scenario's last tick or ``stop()``.

        Each tick's samples are followed by RIG_STATUS(tick), which tells the controller
        that the samples of that tick are complete. Tick 0's samples go out on request
        (SYNC_HELLO), as often as asked, without a new noise draw.
        """
        sc = self.scenario
        k = 0
        omega_p = sc.omega_p_rad_per_s(0.0)
        self.log.record(0, plant_row(self.plant, omega_p))
        last_heard = time.monotonic()
        while k < sc.ticks and not stop():
            msg = self.bus.recv(timeout=0.5)
            self.faults.restore_link()
            if msg is None:
                if time.monotonic() - last_heard > timeout_s:
                    raise TimeoutError(f"lockstep: no sync for {timeout_s:.0f} s at tick {k}")
                continue
            last_heard = time.monotonic()
            # In lockstep, amplifier time is tick time: a command is valid for its tick.
            frame = self._handle(msg, k * sc.t_s_s)
            if frame is None or frame.name != "LOCKSTEP_SYNC":
                continue
            tick = int(frame.values["SYNC_TICK"])
            if tick == SYNC_HELLO and k == 0:
                self._publish(omega_p, 0.0, draw=self._samples is None)
                self._status(0)
            elif tick == k:
                self.plant.step(self.servo_p.command_v, self.servo_m.command_v, omega_p,
                                sc.t_s_s)  # fmt: skip
                k += 1
                omega_p = sc.omega_p_rad_per_s(k * sc.t_s_s)
                if k < sc.ticks:
                    self.log.record(k, plant_row(self.plant, omega_p))
                    self.faults.tick(k * sc.t_s_s)
                    self._publish(omega_p, k * sc.t_s_s)
                    self._status(k)
