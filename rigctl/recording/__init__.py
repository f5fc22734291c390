"""Complete recordings of a run in MCAP, split by job: :mod:`~rigctl.recording.schema`
(what a recording holds), :mod:`~rigctl.recording.writer` (the sink that records),
:mod:`~rigctl.recording.reader` (what replay reads) and
:mod:`~rigctl.recording.provenance` (where the run came from)."""
