"""Telemetry: what the runtime tells the outside about each tick and each frame.

The runtime hands records to a :class:`Sink` and never waits for it: sinks queue and do
their work (Rerun, MCAP) on their own thread, dropping and counting under overload.
"""
