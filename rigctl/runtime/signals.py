"""SIGINT and SIGTERM become a stop request that the loop honours at its next tick, so
the safe commands go out before the process ends."""

from __future__ import annotations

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
