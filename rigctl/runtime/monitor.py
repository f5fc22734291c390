"""The sensor monitor: what the controller has heard, and what follows from it for safety.

A plain object: it is told each sample with its reception time and is asked with the
present time, so every decision (armed, stale, stuck, second sender) is tested without a
bus, a process or a clock. Times are CLOCK_MONOTONIC seconds; a sample's time is its
frame's reception by the kernel, not the moment the loop got round to reading it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rigctl.runtime.safety import Cause, SafetyFault

if TYPE_CHECKING:
    from rigctl.params import SafetyParams

# a gap of up to 1.5 sensor cycles still counts as "on cycle" (one frame's jitter, no loss)
ON_CYCLE_GAP = 1.5


@dataclass(frozen=True)
class Sample:
    value: float
    received_s: float  # monotonic time at which the kernel received the frame
    repeats: int = 0  # how many frames before this one carried the same value
    run: int = 1  # frames in a row, this one included, each within ON_CYCLE_GAP cycles


@dataclass(frozen=True)
class SensorSpec:
    """One sensor frame as the monitor sees it: its DBC id and cycle, and whether noise
    makes a long run of equal values a fault (a transducer, not the drive's speed)."""

    frame_id: int
    cycle_s: float
    noisy: bool


@dataclass(frozen=True)
class MonitorLimits:
    """``stale_ticks``: ticks without a new valid frame before a sensor is lost;
    ``stuck_frames``: equal values in a row before a noisy transducer is stuck;
    ``arm_cycles``: frames in a row on cycle that every sensor must deliver to arm;
    ``sequence_breaks`` within ``sequence_window_s``: alive-counter breaks of one id that
    mean a second node sends with it."""

    t_s_s: float
    stale_ticks: int
    stuck_frames: int
    arm_cycles: int
    # a restart of a sender or a lost burst breaks a sequence once; an interleaved second
    # sender breaks it at its first frame and again at the next genuine one
    sequence_breaks: int = 2
    sequence_window_s: float = 1.0

    @classmethod
    def unchecked(cls) -> MonitorLimits:
        """Limits that never fault: for a rig interface that no loop supervises."""
        return cls(1.0, 2**31, 2**31, 1, 2**31)

    @classmethod
    def of(cls, t_s_s: float, safety: SafetyParams) -> MonitorLimits:
        return cls(t_s_s, safety.stale_ticks, safety.stuck_frames, safety.arm_cycles)


class SensorMonitor:
    def __init__(self, sensors: dict[str, SensorSpec], limits: MonitorLimits) -> None:
        self.sensors = sensors
        self.limits = limits
        self.samples: dict[str, Sample] = {}
        self._breaks: dict[str, deque[float]] = {}
        self._foreign: dict[str, int] = {}  # our own ids, sent by another node
        self._seen_at_tick: dict[str, float] = {}
        self._missed_ticks: dict[str, int] = dict.fromkeys(sensors, 0)

    def _fid(self, name: str) -> str:
        return f"{name} (0x{self.sensors[name].frame_id:03X})"

    # ----------------------------------------------------------------- evidence

    def observe(self, name: str, value: float, received_s: float) -> None:
        """A valid sample of sensor ``name``."""
        old = self.samples.get(name)
        if old is None:
            self.samples[name] = Sample(value, received_s)
            return
        repeats = old.repeats + 1 if old.value == value else 0
        on_cycle = received_s - old.received_s <= ON_CYCLE_GAP * self.sensors[name].cycle_s
        run = old.run + 1 if on_cycle else 1
        self.samples[name] = Sample(value, max(received_s, old.received_s), repeats, run)

    def sequence_break(self, name: str, received_s: float) -> None:
        """A frame of ``name`` with a valid CRC whose alive counter broke the sequence."""
        breaks = self._breaks.setdefault(name, deque())
        breaks.append(received_s)
        while breaks and breaks[0] < received_s - self.limits.sequence_window_s:
            breaks.popleft()

    def foreign_frame(self, label: str) -> None:
        """A frame with one of the controller's own ids (``label``: its name and id) that
        the controller did not send."""
        self._foreign[label] = self._foreign.get(label, 0) + 1

    def forget(self) -> None:
        """Drop what was heard so far (before arming, after the warm-up)."""
        self.samples.clear()
        self._breaks.clear()
        self._seen_at_tick.clear()
        self._missed_ticks = dict.fromkeys(self.sensors, 0)

    # ----------------------------------------------------------------- decisions

    def arming_status(self, now_s: float) -> str | None:
        """None when every sensor has delivered ``arm_cycles`` frames in a row on its
        cycle, the newest within one cycle of ``now_s``; else what is missing."""
        missing = []
        for name, spec in self.sensors.items():
            sample = self.samples.get(name)
            if sample is None:
                missing.append(f"{self._fid(name)}: no frame")
            elif now_s - sample.received_s > ON_CYCLE_GAP * spec.cycle_s:
                age_ms = 1e3 * (now_s - sample.received_s)
                missing.append(f"{self._fid(name)}: silent for {age_ms:.0f} ms")
            elif sample.run < self.limits.arm_cycles:
                missing.append(
                    f"{self._fid(name)}: {sample.run} of {self.limits.arm_cycles} frames on its "
                    f"{1e3 * spec.cycle_s:.0f} ms cycle"
                )
        return "; ".join(missing) or None

    def newest_s(self) -> float:
        return max(s.received_s for s in self.samples.values())

    def _ticks_old(self, sample: Sample, now_s: float) -> int:
        """Whole ticks since the sample's reception: real time's staleness measure."""
        return int(max(0.0, now_s - sample.received_s) / self.limits.t_s_s)

    def fresh(self, now_s: float) -> bool:
        """Whether every sensor has a sample younger than ``stale_ticks`` ticks."""
        return len(self.samples) == len(self.sensors) and all(
            self._ticks_old(s, now_s) < self.limits.stale_ticks for s in self.samples.values()
        )

    def check_integrity(self) -> None:
        """Raises SafetyFault(SECOND_SENDER) when another node sends with our ids or with
        a sensor's id."""
        for name, count in self._foreign.items():
            if count:
                raise SafetyFault(
                    Cause.SECOND_SENDER,
                    f"{name}: {count} frame(s) with the controller's id that it did not send",
                )
        for name, breaks in self._breaks.items():
            if len(breaks) >= self.limits.sequence_breaks:
                raise SafetyFault(
                    Cause.SECOND_SENDER,
                    f"{self._fid(name)}: alive counter broken {len(breaks)} times within "
                    f"{self.limits.sequence_window_s:g} s (a second sender on its id)",
                )

    def check(self, now_s: float, *, by_ticks: bool) -> tuple[float, ...]:
        """Once per tick: the newest value of each sensor (in the order of ``sensors``), or
        SafetyFault for a second sender, a lost sensor or a stuck transducer.

        A sensor is lost after ``stale_ticks`` ticks without a new valid frame: in real
        time by the sample's age (a loop catching up after a stall runs ticks back to back,
        with no time for new frames); in lockstep (``by_ticks``), where every tick must
        bring its own samples, by the ticks that brought none.
        """
        self.check_integrity()
        lim = self.limits
        values = []
        for name, spec in self.sensors.items():
            sample = self.samples.get(name)
            if sample is None:
                raise SafetyFault(Cause.RIG_LOST, f"{self._fid(name)}: no valid frame yet")
            fresh = sample.received_s != self._seen_at_tick.get(name)
            self._missed_ticks[name] = 0 if fresh else self._missed_ticks[name] + 1
            self._seen_at_tick[name] = sample.received_s
            age_s = max(0.0, now_s - sample.received_s)
            missed = self._missed_ticks[name] if by_ticks else self._ticks_old(sample, now_s)
            if missed >= lim.stale_ticks:
                raise SafetyFault(Cause.RIG_LOST,
                    f"{self._fid(name)} without a new valid frame for {missed} ticks, "
                    f"the last {1e3 * age_s:.0f} ms ago")  # fmt: skip
            if spec.noisy and sample.repeats + 1 >= lim.stuck_frames:
                raise SafetyFault(Cause.SENSOR_STUCK,
                    f"{self._fid(name)} stuck at {sample.value:g} for {sample.repeats + 1} "
                    "frames")  # fmt: skip
            values.append(sample.value)
        return tuple(values)
