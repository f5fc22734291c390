"""MCAP recordings read back by independent readers: the ``mcap`` library (summary and
streaming paths), Rerun's MCAP import; a SIGKILL loses at most the last second; an
overloaded sink drops and counts instead of blocking."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import jsonschema
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from rigctl.params import CONFIG_DIR, load_scenario
from rigctl.recording.reader import read_recording
from rigctl.recording.writer import McapSink
from rigctl.replay import replay
from rigctl.telemetry.queue import TelemetryQueue

from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parent.parent
RERUN = ROOT / ".venv" / "bin" / "rerun"

# controller frames on the bus, and the rig's
TX_IDS = {0x080, 0x200, 0x201, 0x300}
RX_IDS = {0x100, 0x101, 0x102, 0x301}


def short_scenario(directory: Path, duration_s: float, name: str = "short") -> Path:
    """A copy of configs/ with a scenario of ``duration_s`` on the paper's references."""
    configs = directory / "configs"
    if not configs.exists():
        shutil.copytree(CONFIG_DIR, configs)
    path = configs / "scenarios" / f"{name}.toml"
    path.write_text(
        f'[scenario]\nbase = "paper.toml"\nname = "{name}"\nduration_s = {duration_s}\n'
    )
    return path


@pytest.fixture(scope="module")
def lockstep_recording(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    scenario = load_scenario(short_scenario(tmp, 10.0))
    sink = McapSink(tmp / "run.mcap", scenario, lockstep=True)
    loop, _, outcome, frames = run_over_virtual_bus(scenario, sink, lockstep=True)
    sink.close()
    assert outcome.exit_code == 0, outcome.message
    return tmp / "run.mcap", scenario, loop, frames


def test_lockstep_recording_is_on_the_scenario_clock(lockstep_recording):
    """Every message's log and publish time is t = k·T_s of its tick from the clock origin
    in the metadata (a 10 s scenario spans 10 s, ticks at 20 Hz), so a viewer's timeline
    is the scenario's; the wall clock stays in the payloads."""
    path, scenario, _, _ = lockstep_recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        run = {m.name: m.metadata for m in reader.iter_metadata()}["rigctl.run"]
        origin = int(run["clock_origin_ns"])
        times = [(channel.topic, message.log_time, message.publish_time, json.loads(message.data))
                 for _, channel, message in reader.iter_messages(log_time_order=False)]  # fmt: skip
    assert run["log_time"] == "scenario clock"
    t_s_ns = round(scenario.t_s_s * 1e9)
    for topic, log_ns, publish_ns, payload in times:
        if topic == "/log":  # foxglove.Log: its own timestamp is the log time
            stamp = payload["timestamp"]
            assert log_ns == publish_ns == stamp["sec"] * 10**9 + stamp["nsec"], payload
        else:
            assert log_ns == publish_ns == origin + payload["tick"] * t_s_ns, (topic, payload)
    logs = [(p["level"], p["message"]) for topic, _, _, p in times if topic == "/log"]
    assert [(level, m.split(":")[0]) for level, m in logs] == [
        (2, "INIT -> ARMED"),
        (2, "ARMED -> RUNNING"),
        (3, "RUNNING -> SAFE_STOP"),
    ]
    ticks = [log_ns for topic, log_ns, _, _ in times if topic == "/control/tick"]
    assert ticks == [origin + k * t_s_ns for k in range(scenario.ticks)]
    assert [log_ns for _, log_ns, _, _ in times] == sorted(log_ns for _, log_ns, _, _ in times)
    walls = [p["wall_s"] for topic, _, _, p in times if topic == "/scheduler"]
    assert walls[-1] - walls[0] < 0.5 * scenario.duration_s  # lockstep ran faster than that
    assert_rerun_finds_no_issue(path, {t for t, *_ in times})


def assert_rerun_finds_no_issue(path, topics):
    """`rerun mcap check`: every channel (``topics``) "ok", no structural or timeline issue."""
    check = subprocess.run([RERUN, "mcap", "check", path], capture_output=True, text=True,
                           timeout=60)  # fmt: skip
    assert check.returncode == 0, check.stdout + check.stderr
    rows = [r for r in map(str.split, check.stdout.splitlines()) if len(r) > 3 and r[3][0] == "/"]
    assert {r[3] for r in rows} == set(topics), check.stdout
    assert all(r[0] == "ok" for r in rows), check.stdout


def test_channels_schemas_and_counts_by_the_mcap_reader(lockstep_recording):
    path, scenario, loop, frames = lockstep_recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[i]: n for i, n in summary.statistics.channel_message_counts.items()}
        assert counts["/control/tick"] == counts["/scheduler"] == scenario.ticks == 200
        assert counts["/can/rx"] == sum(m.arbitration_id in RX_IDS for m in frames)
        assert counts["/can/tx"] == sum(m.arbitration_id in TX_IDS for m in frames)
        assert counts["/safety/state"] == 3  # INIT -> ARMED -> RUNNING -> SAFE_STOP
        assert counts["/can/signals/DP_SENSOR"] == scenario.ticks
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
        # every message is valid against its channel's schema
        validators = {
            c.id: jsonschema.Draft202012Validator(json.loads(summary.schemas[c.schema_id].data))
            for c in summary.channels.values()
        }
        seen = Counter()
        ticks, dp_frames = [], []
        for _, channel, message in reader.iter_messages(log_time_order=False):
            payload = json.loads(message.data)
            validators[channel.id].validate(payload)
            seen[channel.topic] += 1
            if channel.topic == "/control/tick":
                ticks.append(payload)
            elif channel.topic == "/can/signals/DP_SENSOR":
                dp_frames.append(payload)
        assert seen == Counter(counts)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    # lockstep: one Δp frame before each tick, and that is the sample the tick used
    assert [f["DP_PA"] for f in dp_frames] == [t["dp_pa"] for t in ticks]
    assert [f["tick"] for f in dp_frames] == [t["tick"] for t in ticks] == list(range(200))
    assert [t["u_p_sent_v"] for t in ticks] == [row[13] for row in loop.trace.control]

    configs = path.parent / "configs"
    assert metadata["rigctl.config"] == {
        name: (configs / name).read_text()
        for name in ("scenarios/short.toml", "scenarios/paper.toml", "rig.toml", "controller.toml")
    }
    run = metadata["rigctl.run"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()  # fmt: skip
    assert run["git_revision"] == head and run["scenario_file"] == "scenarios/short.toml"
    summary_meta = metadata["rigctl.summary"]
    assert summary_meta["ticks"] == "200" and json.loads(summary_meta["dropped"]) == {}


def test_rerun_imports_the_mcap(lockstep_recording, tmp_path):
    from rerun.chunk import RrdReader

    path, scenario, _, _ = lockstep_recording
    out = subprocess.run([RERUN, "mcap", "convert", path, "-o", tmp_path / "from_mcap.rrd"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = Counter()
    metadata = set()
    for chunk in RrdReader(tmp_path / "from_mcap.rrd").stream():
        batch = chunk.to_record_batch()
        if "McapMessage:data" in batch.schema.names:  # one row per MCAP message
            rows[chunk.entity_path] += len(batch) - batch["McapMessage:data"].null_count
        metadata.update(batch.schema.names)
    assert rows["/control/tick"] == rows["/scheduler"] == scenario.ticks
    assert rows["/can/signals/SERVO_P_CMD"] == scenario.ticks + 1  # and the safe stop's
    assert {"rigctl.config", "rigctl.run", "rigctl.summary"} <= metadata


KILLED_RUN = """
import sys, threading, time, can
from rigctl.params import load_scenario
from rigctl.runtime.loop import ControlLoop
from rigctl.runtime.rig_io import RigInterface
from rigctl.recording.writer import McapSink
from virtual_rig.nodes import VirtualRig

scenario = load_scenario(sys.argv[1])
rig_bus, ctl_bus = (can.Bus(interface="virtual", channel="killed") for _ in range(2))
rig = VirtualRig(rig_bus, scenario)
threading.Thread(target=rig.run_realtime, daemon=True).start()
sink = McapSink(sys.argv[2], scenario)
print("recording", flush=True)
ControlLoop(RigInterface(ctl_bus), scenario, sink=sink).run()
"""


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    scenario_path = short_scenario(tmp_path, 10.0)
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, scenario_path, path], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout.readline() == "recording\n"
        time.sleep(3.0)
    finally:
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    # the mcap library's streaming reader, up to where the file stops
    last = {}
    with open(path, "rb") as f, pytest.raises(EndOfFile):  # no footer: no summary written
        for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
            last[channel.topic] = message.log_time / 1e9
    loss = {topic: killed_at - t for topic, t in last.items() if topic in ("/can/rx", "/scheduler")}
    print(
        f"SIGKILL: lost the last {loss['/scheduler']:.3f} s of ticks, {loss['/can/rx']:.3f} s of frames"
    )
    assert 0 < loss["/scheduler"] <= 1.0 and 0 < loss["/can/rx"] <= 1.0
    # rigctl's own reader: every tick up to the cut, and they replay bit for bit
    rec = read_recording(path)
    assert not rec.complete and rec.cut_off
    assert [t["tick"] for t in rec.ticks] == list(range(len(rec.ticks)))
    assert len(rec.ticks) * 0.05 >= 2.0
    result = replay(rec)
    assert result.exit_code == 0 and result.ticks == len(rec.ticks), result.report()
    assert any("cut off" in note for note in result.notes)


class _Slow:
    """A consumer stuck for ``stall_s`` on its first batch: the telemetry of an overload."""

    def __init__(self, stall_s):
        self.stall_s, self.items, self.closed_with = stall_s, [], None

    def write(self, batch, dropped):
        if batch and not self.items:
            time.sleep(self.stall_s)
        self.items += batch

    def close(self, dropped):
        self.closed_with = dict(dropped)


def test_an_overloaded_sink_drops_and_counts_but_never_blocks():
    consumer = _Slow(stall_s=0.5)
    q = TelemetryQueue(consumer, name="test", capacity=100)
    q.put("tick", -1, wake=True)  # the worker takes it and stalls
    time.sleep(0.05)
    started = time.perf_counter()
    for i in range(1000):
        q.put("tick", i, wake=True)
    q.put("state", "kept", keep=True)
    put_s = (time.perf_counter() - started) / 1001
    q.close()
    assert put_s < 50e-6  # never waits for the stalled worker
    assert q.dropped == Counter({"tick": 900}) and consumer.closed_with == {"tick": 900}
    assert consumer.items == [-1, *range(100), "kept"]


def test_the_foxglove_layout_plots_what_a_recording_holds(lockstep_recording):
    """Every message path of rigctl/telemetry/foxglove_layout.json (Plot, StateTransitions
    and Log panels) names a channel of the recording and a field its messages have."""
    path, _, _, _ = lockstep_recording
    layout = json.loads((ROOT / "rigctl" / "telemetry" / "foxglove_layout.json").read_text())
    first = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            first.setdefault(channel.topic, json.loads(message.data))
    panels = layout["configById"]
    paths = [p["value"] for c in panels.values() for p in c.get("paths", [])]
    assert len(paths) >= 10 and panels["Log!log"]["topicToRender"] in first
    for value in paths:
        topic, *fields = value.split(".")
        payload = first[topic]
        for name in fields:
            payload = payload[name]
        assert isinstance(payload, float | int | str), value

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
