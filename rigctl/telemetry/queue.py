"""The hand-over from the control loop's thread to a telemetry worker thread.

The loop never waits on telemetry: :meth:`TelemetryQueue.put` appends to a deque (atomic
under the GIL) or, when ``capacity`` items are already waiting, drops the item and counts
it by kind. The worker wakes when the producer marks the end of a tick, takes everything
queued and hands it to its consumer in one call. It so runs right after a tick, while the
loop waits for its next deadline, and does not contend for the GIL with the next tick's
computation. Without ticks (before the first, in a safe stop) it wakes every ``wake_s``.
"""

from __future__ import annotations

import contextlib
import threading
from collections import Counter, deque
from collections.abc import Mapping
from typing import Generic, Protocol, TypeVar

from rigctl.errors import RigctlError

T = TypeVar("T")
T_contra = TypeVar("T_contra", contravariant=True)


class TelemetryError(RigctlError, RuntimeError):
    """A telemetry worker failed; the message names the sink and the cause."""


class Consumer(Protocol[T_contra]):
    """The worker side of a queue: sees every batch, then the final drop counts."""

    def write(self, batch: list[T_contra], dropped: Mapping[str, int]) -> None:
        """Take a batch (possibly empty: a wake-up without items, for timed flushes)."""

    def close(self, dropped: Mapping[str, int]) -> None:
        """Flush and finish; ``dropped`` is what never reached :meth:`write`."""


class TelemetryQueue(Generic[T]):
    """A bounded queue from one producer thread to one worker thread and its consumer."""

    def __init__(
        self, consumer: Consumer[T], *, name: str, capacity: int = 1 << 16, wake_s: float = 0.5
    ) -> None:
        self.name = name
        self.capacity = capacity
        self.wake_s = wake_s
        self.dropped: Counter[str] = Counter()
        self.error: BaseException | None = None
        self._consumer = consumer
        self._items: deque[T] = deque()
        self._wake = threading.Event()
        self._closing = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"telemetry {name}", daemon=True)
        self._thread.start()

    def put(self, kind: str, item: T, *, wake: bool = False, keep: bool = False) -> None:
        """Queue ``item`` without blocking; ``wake`` the worker (the end of a tick); ``keep``
        it even beyond ``capacity`` (rare records that must not be lost)."""
        if self.error is not None or (not keep and len(self._items) >= self.capacity):
            self.dropped[kind] += 1
        else:
            self._items.append(item)
        if wake:
            self._wake.set()

    def wake(self) -> None:
        """Let the worker take what is queued (the end of a tick without a record)."""
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait(self.wake_s)
            self._wake.clear()
            closing = self._closing
            # only this thread pops, so the length read here is a lower bound of what is there
            batch = [self._items.popleft() for _ in range(len(self._items))]
            try:
                self._consumer.write(batch, self.dropped)
            except Exception as exc:  # the sink is broken: from now on put() drops and counts
                self.error = exc
                self.dropped["failed_batch"] += len(batch)
                return
            if closing and not self._items:
                return

    def close(self, timeout_s: float = 30.0) -> None:
        """Drain the queue, then close the consumer; raises :class:`TelemetryError` if the
        worker failed or did not finish within ``timeout_s``."""
        if self._closed:
            return
        self._closed = True
        self._closing = True
        self._wake.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TelemetryError(f"{self.name}: the worker did not finish within {timeout_s} s")
        if self.error is not None:
            with contextlib.suppress(Exception):  # the first failure is the one to report
                self._consumer.close(self.dropped)
            lost = sum(self.dropped.values())
            raise TelemetryError(
                f"{self.name}: {type(self.error).__name__}: {self.error} ({lost} records lost)"
            ) from self.error
        try:
            self._consumer.close(self.dropped)
        except Exception as exc:
            raise TelemetryError(f"{self.name}: closing failed: {exc}") from exc
