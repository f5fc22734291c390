"""A Ctrl-C that cannot be lost.

Python's default SIGINT handler raises KeyboardInterrupt wherever the main thread is. In
a gc callback or a ``__del__`` (distributed registers a gc callback; its cluster runs
many finalisers) Python prints it as "Exception ignored" and drops it, and a library's
``except BaseException`` may swallow it: the command then ran to its end and exited 0
(seen twice in 40 Ctrl-Cs of ``rigctl campaign``). The handler installed here records
the signal before it raises, so :func:`rigctl.cli_common.run_command` ends a command
that returned after a Ctrl-C as interrupted too; inside :func:`deferred` it only records,
and the code there polls :func:`check` at points where stopping is safe.

A SIGINT that is ignored (a job started in the background by a shell) stays ignored, as
Python leaves it; from a thread other than the main one nothing is installed.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

_state = {"requested": False, "deferred": 0}


def _on_sigint(_signum: int, _frame: FrameType | None) -> None:
    _state["requested"] = True
    if not _state["deferred"]:
        raise KeyboardInterrupt


@contextlib.contextmanager
def _installed() -> Iterator[None]:
    current = signal.getsignal(signal.SIGINT)
    mine = current in (signal.default_int_handler, _on_sigint)
    if threading.current_thread() is not threading.main_thread() or not mine:
        yield
        return
    previous = signal.signal(signal.SIGINT, _on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def handling() -> Iterator[None]:
    """Record every SIGINT in the block (it still raises KeyboardInterrupt outside
    :func:`deferred`); a new block starts with none recorded."""
    _state["requested"] = False
    with _installed():
        yield


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A SIGINT in the block raises nothing: it is recorded for :func:`check`."""
    with _installed():
        _state["deferred"] += 1
        try:
            yield
        finally:
            _state["deferred"] -= 1


def requested() -> bool:
    """Whether a SIGINT came since :func:`handling` began."""
    return bool(_state["requested"])


def check() -> None:
    """Raise KeyboardInterrupt if a SIGINT was recorded."""
    if _state["requested"]:
        raise KeyboardInterrupt


@contextlib.contextmanager
def ends_the_block() -> Iterator[None]:
    """For a block that runs until Ctrl-C by design (a monitor, a served run): the SIGINT
    ends it, and the command goes on as not interrupted."""
    with contextlib.suppress(KeyboardInterrupt):
        yield
    _state["requested"] = False
