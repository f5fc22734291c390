"""Rerun for the controller and the virtual rig: the modes, the viewer or proxy on
loopback, one stream's worker, and the rig's ground truth (the controller's sink:
:mod:`rigctl.telemetry.rerun_sink`).

Modes (``--rerun``), all on loopback only:

- ``spawn[:PORT]``: a native viewer whose server listens on 127.0.0.1:PORT (default 9876;
  an already running viewer there is reused), and the recording streamed to it;
- ``serve[:PORT]``: Rerun's gRPC proxy hosted on 127.0.0.1:PORT; viewers connect with
  ``rerun rerun+http://127.0.0.1:PORT/proxy`` and get everything since the start (the
  proxy lives until the process ends while a viewer is connected);
- ``save:FILE.rrd``: a file, complete once the sink is closed.

The controller and the virtual rig (a separate process) log into one recording: the same
application id (:data:`APPLICATION_ID`) and recording id. The rig's
:class:`RigTruthLogger` takes the same mode text: with ``spawn`` and ``serve`` it connects
to the controller's viewer or proxy, with ``save:FILE.rrd`` it writes ``FILE.rig.rrd``
beside it (open both in one viewer, ``rerun FILE.rrd FILE.rig.rrd``, or join them with
``rerun rrd merge``).

Rerun's usage analytics are switched off with its documented opt-out, ``rerun analytics
disable``, before any recording stream, viewer or server exists.

Logging is off the hot path: records go through a :class:`TelemetryQueue`, and the worker
sends each entity's scalars gathered over up to the mode's ``flush_s`` (0.2 s to a viewer
or proxy, 2 s to a file) with one ``send_columns`` call.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

from rigctl.errors import RigctlError
from rigctl.params import ConfigError
from rigctl.telemetry import blueprint as bp
from rigctl.telemetry.queue import TelemetryQueue

APPLICATION_ID = "rigctl"
DEFAULT_PORT = 9876
LOOPBACK = "127.0.0.1"
# What a served run keeps for viewers that connect late (Rerun drops the oldest beyond it);
# a viewer connected from the start gets every message as it is sent. With Rerun's 1 GiB
# default the process grew with all it sent: an hour of the paper scenario served (rigctl
# sim --rerun serve) peaked at 272 MiB, 245 with this cap, 200 saved to a file.
SERVE_MEMORY_LIMIT = "16MiB"
# How long the sinks gather each entity's samples before one send_columns: live, 0.2 s; to
# a file, which nobody watches as it grows, 2 s. A file sink holds something per chunk
# until the file is closed (likely its footer's index): ~2.5 KiB per send of 12 entities,
# +25 MiB in 10 000 sends, where a viewer's gRPC client stays flat; 2 s sends 10x fewer.
LIVE_FLUSH_S = 0.2
SAVE_FLUSH_S = 2.0


class RerunError(RigctlError):
    """Rerun could not be set up as asked; the message says why."""


@dataclass(frozen=True)
class RerunMode:
    kind: str  # "spawn" | "serve" | "save"
    port: int = DEFAULT_PORT
    path: Path | None = None  # save only

    @property
    def url(self) -> str:
        """Where viewers and other SDKs reach the viewer or proxy (spawn, serve)."""
        return f"rerun+http://{LOOPBACK}:{self.port}/proxy"

    def __str__(self) -> str:
        return f"save:{self.path}" if self.kind == "save" else f"{self.kind}:{self.port}"

    @property
    def flush_s(self) -> float:
        """How long a sink of this mode gathers samples before it sends them."""
        return SAVE_FLUSH_S if self.kind == "save" else LIVE_FLUSH_S


def parse_rerun_mode(text: str) -> RerunMode:
    """``spawn[:PORT]``, ``serve[:PORT]`` or ``save:FILE.rrd``; raises ConfigError."""
    kind, sep, arg = text.partition(":")
    if kind == "save":
        if not arg:
            raise ConfigError(f"--rerun '{text}': give the file, e.g. save:run.rrd")
        return RerunMode("save", path=Path(arg))
    if kind in ("spawn", "serve"):
        if not sep:
            return RerunMode(kind)
        if not arg.isdigit() or not 0 < int(arg) < 65536:
            raise ConfigError(f"--rerun '{text}': the port must be a number in 1..65535")
        return RerunMode(kind, port=int(arg))
    raise ConfigError(f"--rerun '{text}': expected spawn[:PORT], serve[:PORT] or save:FILE.rrd")


def rerun_executable() -> Path:
    """The ``rerun`` binary that comes with rerun-sdk (the same version as the SDK)."""
    return Path(rerun_cli.__file__).with_name("rerun")


def analytics_config_path() -> Path:
    """Rerun's analytics configuration (XDG_CONFIG_HOME/rerun/analytics.json)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rerun" / "analytics.json"


def _analytics_disabled(path: Path) -> bool:
    try:
        return json.loads(path.read_text()).get("analytics_enabled") is False
    except (OSError, ValueError, AttributeError):
        return False


@functools.cache
def disable_analytics() -> None:
    """``rerun analytics disable``: Rerun's documented opt-out, persisted in its config,
    run only where Rerun's analytics are not already off, and said in one line on stderr
    (the project sends nothing off the machine). Called before any recording stream,
    viewer or server starts. Rerun 0.41 has no switch for one process alone."""
    path = analytics_config_path()
    if _analytics_disabled(path):
        return
    try:
        subprocess.run(
            [rerun_executable(), "analytics", "disable"],
            check=True,
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise RerunError(f"could not switch off Rerun's analytics: {exc}") from exc
    print(f"rigctl: switched Rerun's usage analytics off in {path} (rerun analytics enable "
          "turns them on again)", file=sys.stderr)  # fmt: skip


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex((LOOPBACK, port)) == 0


def _await_listening(port: int, timeout_s: float, alive: Callable[[], bool]) -> bool:
    give_up = time.monotonic() + timeout_s
    while not _listening(port) and alive() and time.monotonic() < give_up:
        time.sleep(0.05)
    return _listening(port)


def spawn_viewer(port: int, timeout_s: float = 10.0) -> None:
    """A native viewer with its server on loopback (``rerun.spawn`` binds every interface);
    one already listening on ``port`` is reused."""
    if _listening(port):
        return
    argv = [str(rerun_executable()), "--port", str(port), "--bind", LOOPBACK]
    with tempfile.TemporaryFile() as log:  # the viewer's output, for the error below
        env = {**os.environ, "RERUN_APP_ONLY": "true"}
        proc = subprocess.Popen(argv, stdout=log, stderr=log, start_new_session=True, env=env)
        _await_listening(port, timeout_s, lambda: proc.poll() is None)
        try:
            proc.wait(timeout=1.0)  # a viewer that cannot open a window exits after binding
        except subprocess.TimeoutExpired:
            if _listening(port):
                return
            proc.kill()
        log.seek(0)
        tail = log.read().decode(errors="replace").strip().splitlines()[-1:]
    raise RerunError(
        f"the Rerun viewer did not start on {LOOPBACK}:{port} (exit code {proc.returncode}): "
        f"{tail[0] if tail else 'no output'}; without a display use --rerun serve or save:FILE.rrd"
    )


def serve_proxy(rec: rr.RecordingStream, port: int, layout: rrb.Blueprint) -> None:
    """Rerun's gRPC proxy on loopback (its own default binds every interface), keeping
    SERVE_MEMORY_LIMIT for late viewers."""
    if _listening(port):  # Rerun would only log its bind failure
        raise RerunError(f"{LOOPBACK}:{port} is in use (another viewer or proxy?): serve:PORT")
    sink = rr.GrpcServerSink(bind_ip=LOOPBACK, port=port, server_memory_limit=SERVE_MEMORY_LIMIT)
    rec.set_sinks(sink, default_blueprint=layout)
    if not _await_listening(port, 5.0, lambda: True):
        raise RerunError(f"Rerun's gRPC proxy did not start listening on {LOOPBACK}:{port}")


@contextlib.contextmanager
def sdk_errors(mode: RerunMode) -> Iterator[None]:
    """The Rerun SDK's own failures to open a sink (RuntimeError) as RerunError."""
    try:
        yield
    except RuntimeError as exc:
        raise RerunError(f"--rerun {mode}: {exc}") from exc


def open_stream(mode: RerunMode, recording_id: str, layout: rrb.Blueprint) -> rr.RecordingStream:
    """A recording stream of APPLICATION_ID going where ``mode`` says, with ``layout``: a
    file (save), a proxy this process hosts (serve) or a viewer it spawns or finds (spawn).
    Raises RerunError."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    with sdk_errors(mode):
        if mode.kind == "save":
            assert mode.path is not None
            mode.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(mode.path, default_blueprint=layout)
        elif mode.kind == "serve":
            serve_proxy(rec, mode.port, layout)
        else:
            spawn_viewer(mode.port)
            rec.connect_grpc(mode.url, default_blueprint=layout)
    return rec


def style_series(rec: rr.RecordingStream, series: Sequence[bp.Series]) -> None:
    for s in series:
        rec.log(s.path, rr.SeriesLines(names=list(s.names), colors=list(s.colors)), static=True)


class _Columns:
    """Scalars per entity, gathered over ticks, sent with one ``send_columns`` per entity."""

    def __init__(self) -> None:
        self._data: dict[str, tuple[list[int], list[float], list[tuple[float, ...]]]] = {}
        self.since: float | None = None  # monotonic time of the oldest unsent row

    def add(self, path: str, tick: int, t_s: float, values: tuple[float, ...]) -> None:
        ticks, times, rows = self._data.setdefault(path, ([], [], []))
        ticks.append(tick)
        times.append(t_s)
        rows.append(values)
        if self.since is None:
            self.since = time.monotonic()

    def send(self, rec: rr.RecordingStream) -> None:
        for path, (ticks, times, rows) in self._data.items():
            rec.send_columns(path, *_arrow(ticks, times, rows))
        self._data.clear()
        self.since = None


def _arrow(
    ticks: list[int], times: list[float], rows: list[tuple[float, ...]]
) -> tuple[list[rr.TimeColumn], rr.ComponentColumnList]:
    """The tick and time indexes and the Scalars column of one entity's rows."""
    indexes = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("time", duration=times)]
    return indexes, rr.Scalars.columns(scalars=np.array(rows, dtype=np.float64))


Truth = tuple[int, float, Mapping[str, float]]


class StreamWriter:
    """The worker side of one Rerun stream: the truth samples (a subclass takes more).

    With ``join``, the stream connects to that viewer or proxy once it listens: a gRPC
    client that finds no server gives up and loses its data, and the virtual rig may start
    before the controller; until then Rerun buffers what is logged."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        flush_s: float,
        join: RerunMode | None = None,
        join_timeout_s: float = 60.0,
    ) -> None:
        self.rec = rec
        self.flush_s = flush_s
        self._columns = _Columns()
        self._join = join
        self._give_up = time.monotonic() + join_timeout_s
        _arrow([0], [0.0], [(0.0,)])  # the first build costs ~50 ms (pyarrow): not mid-run

    def _try_join(self) -> None:
        assert self._join is not None
        if _listening(self._join.port):
            self.rec.connect_grpc(self._join.url)
            self._join = None
        elif time.monotonic() > self._give_up:
            raise RerunError(
                f"no Rerun viewer or proxy at {self._join.url}: is the controller running "
                "with the same --rerun mode?"
            )

    def write(self, batch: list[Any], dropped: Mapping[str, int]) -> None:
        if self._join is not None:
            self._try_join()
        for item in batch:
            self._take(item, dropped)
        since = self._columns.since
        if since is not None and time.monotonic() - since >= self.flush_s:
            self._columns.send(self.rec)

    def _take(self, item: Truth, dropped: Mapping[str, int]) -> None:
        tick, t_s, values = item
        for column, value in values.items():
            self._columns.add(f"{bp.TRUTH_ROOT}/{column}", tick, t_s, (float(value),))

    def close(self, dropped: Mapping[str, int]) -> None:
        if self._join is not None:
            self._give_up = time.monotonic()  # last chance, else the data never left
            self._try_join()
        self._columns.send(self.rec)
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()  # writes the .rrd footer; ends a served proxy


class RigTruthLogger:
    """The virtual rig's ground truth (``rig/truth/<column>``) into the controller's
    recording: same application id, the controller's ``recording_id``, the controller's
    ``--rerun`` mode text; from the rig's process, or beside the RerunSink in one process
    (``rigctl sim``). Off the rig's hot path like the sinks.

    With ``spawn`` / ``serve`` it joins the controller's viewer or proxy as soon as that
    listens (within ``join_timeout_s``). :meth:`close` raises TelemetryError if the last
    samples could not be flushed (e.g. a served proxy ended with the controller first)."""

    def __init__(
        self,
        recording_id: str,
        mode: RerunMode | str,
        *,
        join_timeout_s: float = 60.0,
    ) -> None:
        mode = parse_rerun_mode(mode) if isinstance(mode, str) else mode
        disable_analytics()
        # the controller's stream carries the recording's properties and the blueprint
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
        if mode.kind == "save":
            assert mode.path is not None
            self.path: Path | None = truth_path(mode.path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with sdk_errors(mode):
                rec.save(self.path)
        else:
            self.path = None
        style_series(rec, tuple(bp.TRUTH_SERIES.values()))
        join = None if mode.kind == "save" else mode
        writer = StreamWriter(rec, mode.flush_s, join, join_timeout_s)
        self._queue: TelemetryQueue[Truth] = TelemetryQueue(writer, name=f"rerun truth {mode}")

    @property
    def dropped(self) -> Mapping[str, int]:
        return self._queue.dropped

    def log(self, tick: int, t_s: float, values: Mapping[str, float]) -> None:
        """One sample per controller tick; ``values`` keyed by PLANT_COLUMNS names, ``t_s``
        the controller's tick time k·T_s (so the time axes agree)."""
        self._queue.put("truth", (tick, t_s, dict(values)), wake=True)

    def close(self) -> None:
        self._queue.close()


def truth_path(path: Path) -> Path:
    """Where the rig saves beside the controller's ``save:FILE.rrd``: ``FILE.rig.rrd``."""
    return path.with_name(path.stem + ".rig" + (path.suffix or ".rrd"))
