"""The records the runtime emits, and the interface of the sinks that take them."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Protocol

import can

from drivers.codec import signal
from rigctl.control.tick import ControlTick


@cache
def _state_names() -> dict[int, str]:
    choices = signal("RIGCTL_HEARTBEAT", "HB_STATE").choices or {}
    return {int(value): str(name) for value, name in choices.items()}


def state_name(state: int) -> str:
    """A safety state's name as the heartbeat's HB_STATE value table in the DBC gives it."""
    return _state_names().get(int(state), f"state {int(state)}")


@dataclass(frozen=True)
class TickRecord:
    """One tick of the loop: the controller's tick (inputs, internals, commands) and its
    timing."""

    control: ControlTick
    wall_s: float  # time.time() at the tick's start
    lateness_s: float  # real time: wake-up after the deadline; lockstep: 0
    compute_s: float  # read -> write of this tick
    state: int  # SafetyState


@dataclass(frozen=True)
class StateChange:
    """A safety state transition with its cause."""

    tick: int
    wall_s: float
    old: int
    new: int
    cause: str


class NullSink:
    """No telemetry."""

    def frame(self, direction: str, msg: can.Message, tick: int) -> None:
        pass

    def tick(self, record: TickRecord) -> None:
        pass

    def state(self, change: StateChange) -> None:
        pass

    def close(self) -> None:
        pass


class Sink(Protocol):
    """Takes records without blocking the caller."""

    def frame(self, direction: str, msg: can.Message, tick: int) -> None:
        """A frame that the runtime received ("rx") or sent ("tx"), in loop tick ``tick``
        (received before that tick's commands, or sent during it)."""

    def tick(self, record: TickRecord) -> None: ...

    def state(self, change: StateChange) -> None: ...

    def close(self) -> None:
        """Flush and finish (the recording is complete after this)."""
