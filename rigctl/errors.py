"""The base of rigctl's own errors, as cantools has one for its own.

Every error the project raises on purpose derives from :class:`RigctlError` (a
configuration or option refused, a frame that fails its checks, a bus that fails, a
safety fault, a recording that cannot be replayed, a telemetry sink that failed), so a
caller tells them from a defect with one ``except``. Those that were a ``ValueError`` or
``RuntimeError`` before keep that base as well. It imports nothing of the project.
"""


class RigctlError(Exception):
    """An error rigctl raises on purpose; its message says what and where."""
