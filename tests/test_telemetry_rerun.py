"""Rerun recordings read back by Rerun itself (its CLI and its Python reader): every
entity once per tick, the rig's truth in the same recording, the blueprint; ``serve`` on
loopback only; analytics switched off before Rerun starts."""

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from rigctl.params import load_scenario
from rigctl.recording.reader import read_recording
from rigctl.recording.writer import McapSink
from rigctl.sim import PLANT_COLUMNS
from rigctl.telemetry import blueprint as bp
from rigctl.telemetry.record import NullSink
from rigctl.telemetry.rerun_link import APPLICATION_ID, RerunError, RigTruthLogger, parse_rerun_mode
from rigctl.telemetry.rerun_options import RECORDING_ID_ENV
from rigctl.telemetry.rerun_sink import RerunSink
from rigctl.telemetry.sinks import add_telemetry_arguments, open_sink

from .conftest import SCENARIOS
from .test_telemetry_mcap import RERUN, ROOT, short_scenario
from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime

CONTROLLER_ENTITIES = {f"/{s.path}" for s in bp.CONTROLLER_SERIES}
TRUTH_ENTITIES = {f"/{s.path}" for s in bp.TRUTH_SERIES.values()}


class TruthTee:
    """The rig's own log, and each row into Rerun: what the virtual rig does with --rerun."""

    def __init__(self, log, truth, t_s_s):
        self.log, self.truth, self.t_s_s = log, truth, t_s_s

    def record(self, tick, row, applied):
        self.log.record(tick, row, applied)
        self.truth.log(tick, tick * self.t_s_s, dict(zip(PLANT_COLUMNS, row, strict=True)))

    def __getattr__(self, name):
        return getattr(self.log, name)


def tee_truth(truth, scenario):
    return lambda rig: setattr(rig, "log", TruthTee(rig.log, truth, scenario.t_s_s))


def rows_by_entity(path, store=None):
    """Non-static rows per entity of a recording, and the rows of some entities."""
    reader = RrdReader(path)
    counts, scalars = Counter(), {}
    for chunk in reader.stream(store=store):
        if chunk.is_static:
            continue
        counts[chunk.entity_path] += chunk.num_rows
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names:
            ticks = batch["tick"].to_pylist()
            values = batch["Scalars:scalars"].to_pylist()
            scalars.setdefault(chunk.entity_path, {}).update(zip(ticks, values, strict=True))
    return counts, scalars


def rerun_cli(*args, timeout=60):
    return subprocess.run([RERUN, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_saved_recordings_have_every_series_per_tick_and_the_truth(tmp_path):
    scenario = load_scenario(short_scenario(tmp_path, 10.0))
    recording_id = uuid.uuid4().hex
    mode = f"save:{tmp_path / 'run.rrd'}"
    sink = RerunSink(parse_rerun_mode(mode), recording_id, scenario)
    truth = RigTruthLogger(recording_id, mode)  # the same --rerun text as the controller's
    loop, rig, outcome, _ = run_over_virtual_bus(
        scenario, sink, lockstep=True, rig_hook=tee_truth(truth, scenario)
    )
    sink.close()
    truth.close()
    assert outcome.exit_code == 0 and truth.path == tmp_path / "run.rig.rrd"
    assert sink.dropped == {} and truth.dropped == {}

    verify = rerun_cli("rrd", "verify", tmp_path / "run.rrd", truth.path)
    assert verify.returncode == 0, verify.stderr
    merge = rerun_cli("rrd", "merge", tmp_path / "run.rrd", truth.path, "-o", tmp_path / "m.rrd")
    assert merge.returncode == 0, merge.stderr

    reader = RrdReader(tmp_path / "m.rrd")
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [
        (APPLICATION_ID, recording_id)
    ]  # controller and rig in one recording
    counts, scalars = rows_by_entity(tmp_path / "m.rrd")
    for entity in CONTROLLER_ENTITIES | TRUTH_ENTITIES:
        assert counts[entity] == scenario.ticks == 200, entity
    assert counts["/safety/state"] == counts["/safety/log"] == 3  # ARMED, RUNNING, SAFE_STOP

    # the values are the loop's and the rig's, tick by tick
    ticks = range(scenario.ticks)
    torque = scalars["/ctl/torque"]
    assert [torque[k] for k in ticks] == [
        [r[1], r[6]] for r in loop.trace.control
    ]  # reference, estimate
    assert [scalars["/ctl/u_p"][k][3] for k in ticks] == [r[13] for r in loop.trace.control]  # sent
    truth_torque = scalars["/rig/truth/tau_true_nm"]
    column = PLANT_COLUMNS.index("tau_true_nm")
    assert [truth_torque[k][0] for k in rig.log.ticks] == [r[column] for r in rig.log.rows]

    # the blueprint: the controller's layout, for this application
    (blueprint,) = reader.blueprints()
    assert blueprint.application_id == APPLICATION_ID
    names = set()
    for chunk in reader.stream(store=blueprint):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in batch.schema.names:
            for row in batch["ViewBlueprint:display_name"].to_pylist():
                names.update(row or ())
    assert {"torque tracking: τ_M reference, estimate, truth [N·m]", "Δp [Pa]", "α_P",
            "u_P = u_FB + u_DC [V]", "scheduler [ms]", "safety state"} <= names  # fmt: skip


def listening_addresses(port):
    """The local addresses with a TCP socket listening on ``port`` (from /proc/net)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:  # LISTEN
                found.add(address)
    return found


SERVING_RUN = """
import sys, uuid
from rigctl.params import load_scenario
from rigctl.telemetry.rerun_link import RigTruthLogger, parse_rerun_mode
from rigctl.telemetry.rerun_sink import RerunSink
from tests.virtual_bus import run_over_virtual_bus
from tests.test_telemetry_rerun import tee_truth

scenario, mode, recording_id = load_scenario(sys.argv[1]), sys.argv[2], sys.argv[3]
truth = RigTruthLogger(recording_id, mode)  # the rig starts first, on the same --rerun
sink = RerunSink(parse_rerun_mode(mode), recording_id, scenario)
run_over_virtual_bus(scenario, sink, lockstep=True, rig_hook=tee_truth(truth, scenario))
truth.close()
print("served", flush=True)
sys.stdin.readline()  # until the viewer has it all
sink.close()
"""


def connections(port, state):
    """How many TCP sockets on ``port`` are in ``state`` (/proc/net/tcp: 01 ESTABLISHED)."""
    n = 0
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        n += fields[3] == state and int(fields[1].partition(":")[2], 16) == port
    return n


def test_serve_listens_on_loopback_only_and_takes_the_rig_truth(tmp_path):
    """A viewer (here Rerun's CLI saving what it receives) connected to the controller's
    proxy sees the controller's and the rig's data as one recording, though the rig's
    logger started before the proxy."""
    scenario = short_scenario(tmp_path, 5.0)
    recording_id, port = uuid.uuid4().hex, free_port()
    controller = subprocess.Popen(
        [sys.executable, "-c", SERVING_RUN, scenario, f"serve:{port}", recording_id],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    viewer = None
    try:
        assert controller.stdout.readline() == "served\n"
        assert listening_addresses(port) == {"0100007F"}  # 127.0.0.1, nothing else
        viewer = subprocess.Popen(
            [RERUN, f"rerun+http://127.0.0.1:{port}/proxy", "--save", tmp_path / "seen.rrd",
             "--bind", "127.0.0.1", "--port", str(free_port())],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        give_up = time.monotonic() + 20
        while connections(port, "01") < 1 and time.monotonic() < give_up:
            time.sleep(0.05)
        time.sleep(1.0)  # the proxy replays what it buffered since the start
    finally:
        controller.communicate("\n", timeout=30)  # the proxy ends with the process
    assert viewer.wait(30) == 0, viewer.stderr.read()
    reader = RrdReader(tmp_path / "seen.rrd")
    assert [r.recording_id for r in reader.recordings()] == [recording_id]
    counts, _ = rows_by_entity(tmp_path / "seen.rrd")
    for entity in CONTROLLER_ENTITIES | TRUTH_ENTITIES:
        assert counts[entity] == 100, entity


SERVING_A_LOT = """
import sys, numpy as np, rerun as rr, rerun.blueprint as rrb
from rigctl.telemetry.rerun_link import serve_proxy

def rss_mib():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024

rec = rr.RecordingStream("rigctl-test", recording_id="memory", send_properties=False)
serve_proxy(rec, int(sys.argv[1]), rrb.Blueprint())
n, samples = 25_000, []
for i in range(800):  # 160 MB of scalars, no viewer connected; RSS after every 10 MB
    rec.send_columns("big", indexes=[rr.TimeColumn("tick", sequence=np.arange(i * n, (i + 1) * n))],
                     columns=rr.Scalars.columns(scalars=np.random.default_rng(i).random(n)))
    if i % 50 == 49:
        rec.flush()
        samples.append(rss_mib())
print(*samples)
"""


def test_a_served_run_keeps_a_bounded_backlog_for_late_viewers():
    """What the proxy keeps for viewers that connect late is capped (SERVE_MEMORY_LIMIT):
    160 MB sent with no viewer, the process's peak RSS is as high after the first 80 MB as
    after all of it (it fluctuates by ±40 MiB as Rerun evicts), where
    Rerun's 1 GiB default kept all of it (+100 MiB every 40 MB sent; an hour of the paper
    scenario served passed 200 MB)."""
    out = subprocess.run([sys.executable, "-c", SERVING_A_LOT, str(free_port())], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    rss = [float(x) for x in out.stdout.split()]
    # the peak of the second 80 MB over that of the first: ~0-30 MiB (uncapped: +200)
    assert max(rss[8:]) - max(rss[:8]) < 80.0, rss


def test_a_file_is_written_in_chunks_of_seconds_a_viewer_in_fifths(tmp_path):
    """Saved, each entity's samples go out every SAVE_FLUSH_S (2 s), since a file sink keeps
    an entry per chunk until it closes; 3 s of 20 Hz samples are 2 chunks an entity (at the
    viewers' 0.2 s, 15), every sample in them."""
    truth = RigTruthLogger(uuid.uuid4().hex, f"save:{tmp_path / 'run.rrd'}")
    start = time.monotonic()
    for k in range(60):
        time.sleep(max(0.0, start + 0.05 * k - time.monotonic()))
        truth.log(k, 0.05 * k, {"tau_true_nm": float(k)})
    truth.close()
    chunks = [c for c in RrdReader(truth.path).stream() if c.entity_path == "/rig/truth/tau_true_nm"
              and not c.is_static]  # fmt: skip
    assert len(chunks) == 2 and sum(c.num_rows for c in chunks) == 60
    assert parse_rerun_mode("save:x.rrd").flush_s == 2.0
    assert parse_rerun_mode("spawn").flush_s == parse_rerun_mode("serve:9000").flush_s == 0.2


def test_analytics_are_off_before_rerun_starts(tmp_path):
    """In a fresh Rerun configuration (its own XDG directories), opening a sink leaves
    Rerun's analytics disabled, by its documented opt-out."""
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config"),
           "XDG_DATA_HOME": str(tmp_path / "data")}  # fmt: skip
    script = (
        "import sys; from rigctl.params import load_scenario; "
        "from rigctl.telemetry.rerun_sink import RerunSink; "
        "from rigctl.telemetry.rerun_link import parse_rerun_mode; "
        "RerunSink(parse_rerun_mode('save:' + sys.argv[2]), 'r', load_scenario(sys.argv[1])).close()"
    )
    scenario = short_scenario(tmp_path, 1.0)
    out = subprocess.run([sys.executable, "-c", script, scenario, tmp_path / "x.rrd"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    config = json.loads((tmp_path / "config" / "rerun" / "analytics.json").read_text())
    assert config["analytics_enabled"] is False
    # said once, where it was written; a second run finds them off and says nothing
    assert f"switched Rerun's usage analytics off in {tmp_path / 'config'}" in out.stderr
    again = subprocess.run([sys.executable, "-c", script, scenario, tmp_path / "y.rrd"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert again.returncode == 0 and "analytics" not in again.stderr, again.stderr


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("save", "give the file"),
        ("serve:http", "the port must be a number"),
        ("serve:70000", "the port must be a number"),
        ("show", "expected spawn[:PORT], serve[:PORT] or save:FILE.rrd"),
    ],
)
def test_bad_modes_are_clear_errors(text, error):
    with pytest.raises(ValueError, match=re.escape(error)):
        parse_rerun_mode(text)


@pytest.mark.skipif("DISPLAY" in os.environ or "WAYLAND_DISPLAY" in os.environ,
                    reason="a display would open a viewer window")  # fmt: skip
def test_spawn_without_a_display_is_a_clear_error(paper):
    with pytest.raises(RerunError, match="without a display use --rerun serve or save"):
        RerunSink(parse_rerun_mode(f"spawn:{free_port()}"), "r", paper)


def test_serve_on_a_port_in_use_is_a_clear_error(paper):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(RerunError, match=f"127.0.0.1:{port} is in use"):
            RerunSink(parse_rerun_mode(f"serve:{port}"), "r", paper)


def test_open_sink_builds_what_the_arguments_ask(tmp_path, paper, monkeypatch):
    monkeypatch.setenv(RECORDING_ID_ENV, "from-the-launcher")
    parser = argparse.ArgumentParser()
    add_telemetry_arguments(parser)
    assert isinstance(open_sink(parser.parse_args([]), paper), NullSink)
    args = parser.parse_args(["--record", str(tmp_path / "r.mcap"), "--rerun",
                              f"save:{tmp_path / 'r.rrd'}"])  # fmt: skip
    assert args.rerun_recording_id == "from-the-launcher"
    sink = open_sink(args, paper)
    assert [type(s) for s in sink.sinks] == [McapSink, RerunSink]
    assert sink.sinks[1].recording_id == "from-the-launcher"
    sink.close()
    assert read_recording(tmp_path / "r.mcap").complete
    with pytest.raises(ValueError, match="expected spawn"):
        open_sink(parser.parse_args(["--rerun", "live"]), paper)


def test_sim_served_says_where_and_serves_until_ctrl_c(tmp_path):
    """`rigctl sim --rerun serve:PORT` ran to its end at once: it now prints its report,
    the address and keeps the proxy on loopback until Ctrl-C, then exits 0."""
    port = free_port()
    scenario = SCENARIOS / "paper_30s.toml"
    proc = subprocess.Popen([sys.executable, "-m", "rigctl.cli", "sim", str(scenario), "--rerun",
                             f"serve:{port}"], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        while "until Ctrl-C" not in lines[-1]:
            lines.append(proc.stdout.readline())
            assert len(lines) < 20 and lines[-1], lines
        assert lines[0].startswith("paper_30s: 600 ticks (full), torque RMS error")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert (
            f"served at {url} until Ctrl-C: connect a viewer with .venv/bin/rerun {url}"
            in (lines[-1])
        )
        time.sleep(0.5)
        assert proc.poll() is None and listening_addresses(port) == {"0100007F"}
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    assert proc.returncode == 0
    assert not listening_addresses(port)
