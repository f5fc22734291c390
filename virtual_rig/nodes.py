"""The rig's nodes on the bus: sensors, pump drive and servo amplifiers around the plant.

Real time: the plant advances on absolute deadlines one sensor cycle apart (the rig
profile's fastest sensor frame: 10 ms, the DBC's cycle time, in the shipped profile), after
each of which the Δp and ω_M transducers and the pump drive publish; the servo amplifiers take
the newest valid command and, with none for AliveTimeoutMs (100 ms), fall back: the pump
valve to 0 V (swashplate to neutral), the motor valve holds its last command.

Lockstep: the controller's LOCKSTEP_SYNC(k) frame, sent after its tick-k commands,
advances the plant by one T_s; the rig then publishes the tick-(k+1) samples. A sync with
the tick index ``SYNC_HELLO`` asks for the present samples again (the controller's start).
The samples are drawn exactly as in ``rigctl.sim.simulate``, so the numbers agree.
"""

from __future__ import annotations

import gc
import logging
import math
import resource
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import can
import numpy as np

from drivers.codec import SYNC_HELLO, FrameError
from drivers.profile import RoleCodec, default_role_codec
from rigctl.names import PLANT_COLUMNS
from rigctl.params import Fault, Scenario
from virtual_rig.faults import FaultInjector
from virtual_rig.plant import HstPlant, initial_plant_state, plant_row


class TruthLogger(Protocol):
    """Takes the plant's truth once per controller tick (rigctl's Rerun truth logger)."""

    def log(self, tick: int, t_s: float, values: Mapping[str, float]) -> None:
        """``values`` keyed by PLANT_COLUMNS names; ``t_s`` = tick · T_s."""


log = logging.getLogger("virtual_rig")

STATUS_PERIOD_S = 0.1  # RIG_STATUS in real time
# Lockstep: how long the rig waits for the controller's first frame (its imports, warm-up
# and certificate gate come first), and how long it may fall silent after it (it sends
# a heartbeat at least every 0.5 s while it waits for the rig, rigctl.runtime.loop)
LOCKSTEP_START_TIMEOUT_S = 60.0
LOCKSTEP_SILENCE_TIMEOUT_S = 5.0
STALL_STEPS = 2  # a real-time cycle that falls more than this many plant steps behind is logged
SECOND_SOURCE_BREAKS = 3  # alive-counter breaks of one command id within 1 s


@dataclass
class ServoAmplifier:
    """Newest valid command, with the amplifier's fallback after its alive timeout.

    The command applies over a whole plant step, so the fallback is taken at the first
    step that would end beyond the timeout: it acts within ``timeout_s`` of the last valid
    command, never later. Interleaved command frames whose alive counters break the
    sequence (``SECOND_SOURCE_BREAKS`` within a second) mean a second command source: the
    amplifier latches its fallback and ignores every command until the rig restarts.
    """

    role: str  # the command it takes: "u_p_v" or "u_m_v" (drivers.profile)
    timeout_s: float
    hold_on_timeout: bool  # True: keep the last command; False: go to 0 V
    command_v: float = 0.0
    last_valid_s: float = -math.inf
    timed_out: bool = True
    latched: str | None = None  # why the amplifier refuses commands
    events: list[tuple[float, str]] = field(default_factory=list)  # (rig time, what)
    _breaks: deque[float] = field(default_factory=deque)

    def accept(self, roles: Mapping[str, float], now_s: float) -> None:
        """A valid command frame's values (by role) at rig time ``now_s``."""
        if self.latched is not None:
            return
        self.command_v = roles[self.role]
        self.last_valid_s = now_s
        self.timed_out = False

    def sequence_break(self, frame_id: int, now_s: float) -> None:
        self._breaks.append(now_s)
        while self._breaks and self._breaks[0] < now_s - 1.0:
            self._breaks.popleft()
        if len(self._breaks) >= SECOND_SOURCE_BREAKS:
            self.latch(f"second command source on 0x{frame_id:03X}", now_s)

    def latch(self, why: str, now_s: float) -> None:
        """Fall back for good: every later command is refused."""
        if self.latched is None:
            self.latched = why
            self._fall_back(now_s, why)

    def _fall_back(self, now_s: float, why: str) -> None:
        self.timed_out = True
        if not self.hold_on_timeout:
            self.command_v = 0.0
        self.events.append((now_s, f"{self.role} fallback: {why}"))
        log.warning("%s at %.3f s: fallback (%s)", self.role, now_s, why)

    def output(self, now_s: float, step_s: float = 0.0) -> float:
        """The command over the plant step [now_s, now_s + step_s]."""
        if not self.timed_out and now_s + step_s - self.last_valid_s > self.timeout_s:
            silent_ms = 1e3 * (now_s - self.last_valid_s)
            self._fall_back(now_s, f"no valid command for {silent_ms:.0f} ms")
        return self.command_v


@dataclass
class RigLog:
    """PLANT_COLUMNS per controller tick (from the heartbeat or the sync), for reports, and
    once per tick to the Rerun truth logger if there is one."""

    t_s_s: float
    truth: TruthLogger | None = None
    ticks: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)
    applied: list[tuple[float, float]] = field(default_factory=list)  # (u_P, u_M) in V

    def record(self, tick: int, row: tuple[float, ...], applied: tuple[float, float]) -> None:
        if self.truth is not None and (not self.ticks or self.ticks[-1] != tick):
            self.truth.log(tick, tick * self.t_s_s, dict(zip(PLANT_COLUMNS, row, strict=True)))
        self.ticks.append(tick)
        self.rows.append(row)
        self.applied.append(applied)

    def torque_rms_error_nm(self, scenario: Scenario, settle_s: float = 2.0) -> float:
        """RMS of true minus reference torque over the logged ticks after ``settle_s``."""
        ticks = np.array(self.ticks)
        keep = ticks * scenario.t_s_s >= settle_s
        if not keep.any():
            return math.nan
        torque = np.array(self.rows)[keep, PLANT_COLUMNS.index("tau_true_nm")]
        ref = np.array([scenario.tau_m_ref_nm(k * scenario.t_s_s) for k in ticks[keep]])
        return float(np.sqrt(np.mean((torque - ref) ** 2)))

    def save(self, path: str, events: list[tuple[float, str]] = ()) -> None:
        """The truth per logged tick, the commands the amplifiers applied then, and the
        amplifiers' events (fallbacks) with their rig times."""
        rows = np.array(self.rows, dtype=float).reshape(-1, len(PLANT_COLUMNS))
        events = sorted(events)
        np.savez(path, ticks=np.array(self.ticks, dtype=np.int64), plant=rows,
                 columns=np.array(PLANT_COLUMNS),
                 applied_v=np.array(self.applied, dtype=float).reshape(-1, 2),
                 event_t_s=np.array([t for t, _ in events], dtype=float),
                 events=np.array([what for _, what in events], dtype=str))  # fmt: skip


class VirtualRig:
    """The emulated rig as a node of its own on the bus: the plant (virtual_rig/plant.py),
    its Δp and ω_M transducers, the pump drive and the two servo amplifiers. The
    controller reaches it only through frames.

    Parameters
    ----------
    bus : can.BusABC
        The rig's bus handle: it receives the servo commands, the controller's heartbeat
        and the lockstep sync, and sends the Δp, ω_M and pump speed frames and its status
        (SERVO_P_CMD, ..., RIG_STATUS in the shipped profile).
    scenario : Scenario
        The plant (``scenario.plant``: the model with the scenario's overrides), the pump
        speed ω_P(t) [rad/s], the noise seed, T_s [s] (lockstep) and the scenario's faults.
    codec : RoleCodec, optional
        Frames <-> values by a rig profile (drivers.profile); the shipped one by default.
    faults : tuple of Fault
        Injected besides the scenario's (virtual_rig/faults.py).
    set_link : callable(bool), optional
        Takes the bus interface down (False) or up (True), for the bus_loss fault.
    truth : TruthLogger, optional
        Gets the plant's true state (PLANT_COLUMNS) once per controller tick.

    Notes
    -----
    :meth:`run_realtime` and :meth:`run_lockstep` change ``plant``, the amplifiers,
    ``log`` (the truth per controller tick) and ``frame_errors``; a bad command frame is
    counted, not raised. run_lockstep raises TimeoutError when the controller is silent
    too long (its ``start_timeout_s`` and ``silence_timeout_s``).
    """

    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        codec: RoleCodec | None = None,
        faults: tuple[Fault, ...] = (),
        set_link: Callable[[bool], None] | None = None,
        truth: TruthLogger | None = None,
    ):
        self.bus = bus
        self.scenario = scenario
        self.codec = default_role_codec() if codec is None else codec
        self.faults = FaultInjector(
            bus, self.codec, scenario.faults + faults, set_link or (lambda up: None)
        )
        self.plant = HstPlant(
            scenario.plant, initial_plant_state(scenario.alpha_m_ref(0.0)), seed=scenario.seed
        )
        self.servo_p = ServoAmplifier("u_p_v", self._alive_timeout_s("u_p_v"), False)
        self.servo_m = ServoAmplifier("u_m_v", self._alive_timeout_s("u_m_v"), True)
        # The motor amplifier starts at the command that holds the initial angle.
        self.servo_m.command_v = scenario.alpha_m_ref(0.0) / scenario.plant.k_m_per_v
        self.log = RigLog(scenario.t_s_s, truth)
        self._safe_stop = _choice(self.codec, "hb_state", "SAFE_STOP")
        self._second_sender = (_choice(self.codec, "hb_fault", "SECOND_SENDER")
                               if self.codec.profile.has("hb_fault") else None)  # fmt: skip
        frames = self.codec.codec
        # per command frame id, the amplifiers it commands (one frame may carry both)
        self._amplifiers: dict[int, list[ServoAmplifier]] = {}
        for amp in (self.servo_p, self.servo_m):
            fid = frames.frame_id(self.codec.message_of(amp.role))
            self._amplifiers.setdefault(fid, []).append(amp)
        self._heartbeat = self.codec.message_of("hb_state")
        self._sync = (
            self.codec.message_of("sync_tick") if self.codec.profile.has("sync_tick") else None
        )
        self.frame_errors = 0
        self._samples: tuple[float, float, float] | None = None
        self.step_s = self.codec.profile.sensor_cycle_s  # real time's plant step [s]

    def _alive_timeout_s(self, role: str) -> float:
        msg = self.codec.profile.db.get_message_by_name(self.codec.message_of(role))
        return 1e-3 * float(msg.dbc.attributes["AliveTimeoutMs"].value)

    # ----------------------------------------------------------------- frames

    def _publish(self, omega_p: float, now_s: float, draw: bool = True) -> None:
        """The three sensor frames (through the fault injector at the rig's time ``now_s``);
        ``draw`` takes a new noisy sample, else resends the last one."""
        if draw or self._samples is None:
            dp, om = self.plant.measure()
            self._samples = (dp, om, omega_p)
        dp, om, op = self._samples
        for target, value in (("DP_SENSOR", dp), ("OMEGA_M_SENSOR", om), ("PUMP_DRIVE_SPEED", op)):
            self.faults.send_sample(target, value, now_s)

    def _status(self, tick: int) -> None:
        if not self.codec.profile.has("rig_tick"):
            return  # a profile without the virtual rig's status frame
        neutral = self.servo_p.timed_out
        latched = self.servo_p.latched is not None or self.servo_m.latched is not None
        self.faults.send(self.codec.encode(self.codec.message_of("rig_tick"), {
            "rig_valves_neutral": float(neutral), "rig_fault_active": float(latched),
            "rig_tick": tick,
        }))  # fmt: skip

    def _handle(self, msg: can.Message, now_s: float) -> tuple[str, dict[str, float]] | None:
        """Servo commands go to their amplifiers; other valid frames are returned as their
        message name and role values."""
        amplifiers = self._amplifiers.get(msg.arbitration_id)
        try:
            frame, roles = self.codec.decode(msg)
        except FrameError as exc:
            if amplifiers is not None:
                self.frame_errors += 1
                log.warning("%s", exc)
                if exc.sequence:
                    for amplifier in amplifiers:
                        amplifier.sequence_break(msg.arbitration_id, now_s)
            return None
        if amplifiers is None:
            return frame.name, roles
        for amplifier in amplifiers:
            amplifier.accept(roles, now_s)
        return None

    def _controller_stopped(self, heartbeat: dict[str, float], now_s: float) -> bool:
        """Whether the controller's heartbeat says SAFE_STOP. If it stopped for a second
        sender, the amplifiers latch their fallback: the frames that follow may be the other
        sender's, in a sequence of their own that no counter check can tell apart."""
        if heartbeat["hb_state"] != self._safe_stop:
            return False
        if self._second_sender is not None and heartbeat["hb_fault"] == self._second_sender:
            for amplifier in (self.servo_p, self.servo_m):
                amplifier.latch("the controller reported a second sender", now_s)
        return True

    @property
    def events(self) -> list[tuple[float, str]]:
        """The amplifiers' fallbacks, (rig time in s, what), for the rig's trace."""
        return self.servo_p.events + self.servo_m.events

    def _applied(self) -> tuple[float, float]:
        return self.servo_p.command_v, self.servo_m.command_v

    # ----------------------------------------------------------------- modes

    def run_realtime(self, duration_s: float | None = None, stop=lambda: False) -> None:
        """Advance on absolute deadlines t_j = t_0 + j·``step_s`` until ``stop()`` or the end.

        After a stall of the rig's own process, the plant takes every step that fell due
        (its physics does not pause), but the sensors publish once, the newest state, and
        resume their cycle: no backlog of samples in a burst. A stall of more than
        STALL_STEPS steps is logged with what the thread did in it (see `_stalled`).
        """
        sc = self.scenario
        self.faults.stop = stop  # a burst of fault frames ends on the stop request too
        # as the controller's loop does: no full collection over the libraries' objects
        # (tens of ms) in the sensor cycle
        gc.collect()
        gc.freeze()
        t0 = time.monotonic()
        j = 0
        omega_p = sc.omega_p_rad_per_s(0.0)
        self._publish(omega_p, 0.0)
        usage = resource.getrusage(resource.RUSAGE_THREAD)
        heard = -1  # the tick of the controller's last heartbeat, for the stall's log line
        step_s = self.step_s
        status_steps = max(1, round(STATUS_PERIOD_S / step_s))
        while not stop() and (duration_s is None or j * step_s < duration_s):
            deadline = t0 + (j + 1) * step_s
            while (remaining := deadline - time.monotonic()) > 0:
                msg = self.bus.recv(timeout=remaining)
                if msg is not None:
                    frame = self._handle(msg, time.monotonic() - t0)
                    if frame is not None and frame[0] == self._heartbeat:
                        tick = int(frame[1].get("hb_tick", j * step_s / sc.t_s_s))
                        heard = tick
                        self.log.record(tick, plant_row(self.plant, omega_p), self._applied())
                        self._controller_stopped(frame[1], time.monotonic() - t0)
            due = max(1, math.floor((time.monotonic() - t0) / step_s) - j)
            if due > STALL_STEPS:
                usage = _stalled(usage, due, j * step_s, heard)
            else:
                usage = resource.getrusage(resource.RUSAGE_THREAD)
            for _ in range(due):
                start_s = j * step_s
                u_p = self.servo_p.output(start_s, step_s)
                u_m = self.servo_m.output(start_s, step_s)
                self.plant.step(u_p, u_m, omega_p, step_s)
                j += 1
                omega_p = sc.omega_p_rad_per_s(j * step_s)
                self.faults.tick(j * step_s)
                if j % status_steps == 0:
                    self._status(j)
            self._publish(omega_p, j * step_s)

    def run_lockstep(
        self,
        stop=lambda: False,
        start_timeout_s: float = LOCKSTEP_START_TIMEOUT_S,
        silence_timeout_s: float = LOCKSTEP_SILENCE_TIMEOUT_S,
        spin_s: float = 0.0,
    ) -> None:
        """One T_s per LOCKSTEP_SYNC, until the scenario's last tick, the controller's
        SAFE_STOP heartbeat (it has left the loop) or ``stop()``. TimeoutError when no frame
        came for ``start_timeout_s`` from the start, or for ``silence_timeout_s`` after the
        first (a controller that ended without its SAFE_STOP heartbeat reaching the rig).

        Each tick's samples are followed by RIG_STATUS(tick), which tells the controller
        that the samples of that tick are complete. Tick 0's samples go out on request
        (SYNC_HELLO), as often as asked, without a new noise draw.

        For ``spin_s`` after each frame the bus is polled without sleeping, if the last
        frame came within it: the controller's next comes within about a millisecond,
        unless the machine is slow or crowded, where a spin only takes the CPU the
        controller needs (only for a process of its own: a spinning thread holds the GIL
        that a controller in the same process needs).
        """
        sc = self.scenario
        self.faults.stop = stop
        k = 0
        omega_p = sc.omega_p_rad_per_s(0.0)
        self.log.record(0, plant_row(self.plant, omega_p), self._applied())
        last_heard, timeout_s = time.monotonic(), start_timeout_s
        spin_pays = True  # the last frame came within spin_s of the one before
        while k < sc.ticks and not stop():
            msg = self._recv_lockstep(spin_until_s=last_heard + spin_s if spin_pays else 0.0)
            self.faults.restore_link()
            if msg is None:
                if time.monotonic() - last_heard > timeout_s:
                    raise TimeoutError(f"lockstep: no frame from the controller for "
                                       f"{timeout_s:g} s at tick {k}")  # fmt: skip
                continue
            heard = time.monotonic()
            spin_pays = heard - last_heard <= spin_s
            last_heard, timeout_s = heard, silence_timeout_s
            # In lockstep, amplifier time is tick time: a command is valid for its tick.
            frame = self._handle(msg, k * sc.t_s_s)
            if frame is not None and frame[0] == self._heartbeat:
                if self._controller_stopped(frame[1], k * sc.t_s_s):
                    log.info("lockstep: the controller stopped at tick %d", k)
                    return
                continue
            if frame is None or frame[0] != self._sync:
                continue
            tick = int(frame[1]["sync_tick"])
            if tick == SYNC_HELLO and k == 0:
                self._publish(omega_p, 0.0, draw=self._samples is None)
                self._status(0)
            elif tick == k:
                self.plant.step(*self._applied(), omega_p, sc.t_s_s)
                k += 1
                omega_p = sc.omega_p_rad_per_s(k * sc.t_s_s)
                if k < sc.ticks:
                    self.log.record(k, plant_row(self.plant, omega_p), self._applied())
                    self.faults.tick(k * sc.t_s_s)
                    self._publish(omega_p, k * sc.t_s_s)
                    self._status(k)

    def _recv_lockstep(self, spin_until_s: float) -> can.Message | None:
        """The next frame: polled for until the monotonic ``spin_until_s``, then waited
        for up to 50 ms."""
        while time.monotonic() < spin_until_s:
            if (msg := self.bus.recv(timeout=0.0)) is not None:
                return msg
        return self.bus.recv(timeout=0.05)


def _stalled(
    before: resource.struct_rusage, due: int, at_s: float, heard: int
) -> resource.struct_rusage:
    """Log a stall of the real-time cycle with the thread's CPU time, page faults and
    context switches in it (little CPU and no involuntary switch say the machine held the
    thread: on a VM, a first touch of memory can wait tens of ms on the hypervisor), and
    the controller's tick last heard, which places the stall among the controller's ticks."""
    now = resource.getrusage(resource.RUSAGE_THREAD)
    cpu_ms = (now.ru_utime + now.ru_stime - before.ru_utime - before.ru_stime) * 1e3
    log.warning("the cycle stalled at %.3f s: %d plant steps fell due at once (in it %.1f ms "
                "of CPU, %d page faults, %d involuntary switches); the controller's last "
                "heartbeat: tick %d", at_s, due, cpu_ms,
                now.ru_minflt + now.ru_majflt - before.ru_minflt - before.ru_majflt,
                now.ru_nivcsw - before.ru_nivcsw, heard)  # fmt: skip
    return now


def _choice(codec: RoleCodec, role: str, name: str) -> int:
    """The value of a heartbeat signal's named choice in the DBC's value table."""
    m = codec.profile.role(role)
    sig = codec.profile.db.get_message_by_name(m.message).get_signal_by_name(m.signal)
    return next(int(value) for value, label in (sig.choices or {}).items() if str(label) == name)
