"""Signals as requests the loop honours at its next tick: SIGINT and SIGTERM stop (the safe
commands go out before the process ends), SIGUSR1 asks for a re-arm after a safe stop."""

from __future__ import annotations

import ctypes
import ctypes.util
import signal


class StopRequest:
    def __init__(self) -> None:
        self.signal: int | None = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        self.signal = signum

    def __call__(self) -> bool:
        return self.signal is not None


class RearmRequest:
    """True once after each SIGUSR1."""

    def __init__(self) -> None:
        self._pending = False
        signal.signal(signal.SIGUSR1, self._handle)

    def _handle(self, _signum: int, _frame: object) -> None:
        self._pending = True

    def __call__(self) -> bool:
        pending, self._pending = self._pending, False
        return pending


def die_with_parent() -> None:
    """In a child, before exec: SIGTERM when the parent dies (even by SIGKILL), so no
    controller, rig or load process outlives what started it."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
