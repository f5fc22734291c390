"""The base of rigctl's own errors, as cantools has one for its own.

Every error the project raises on purpose derives from :class:`RigctlError` (a
configuration or option refused, a frame that fails its checks, a bus that fails, a
safety fault, a recording that cannot be replayed, a telemetry sink that failed, an
output that cannot be written), so a caller tells them from a defect with one
``except``. Those that were a ``ValueError`` or ``RuntimeError`` before keep that base as
well. It imports nothing of the project.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

EXIT_OUTPUT = 74  # sysexits' EX_IOERR: the work was done, an output could not be written


class RigctlError(Exception):
    """An error rigctl raises on purpose; its message says what and where."""


class OutputError(RigctlError):
    """An output that passed its check before the work (rigctl.preflight.outputs) and
    still could not be written after it: the disk full, its directory removed meanwhile."""


@contextlib.contextmanager
def writing(option: str, path: Path) -> Iterator[None]:
    """The block writes ``path``, the output of ``option``: an OSError in it becomes an
    OutputError ``OPTION PATH: reason`` (``OPTION DIR: FILE: reason`` for a file in it)."""
    try:
        yield
    except OSError as exc:
        inside = exc.filename is not None and str(exc.filename) != str(path)
        where = f"{exc.filename}: " if inside else ""
        raise OutputError(f"{option} {path}: {where}{exc.strerror or exc}") from exc
