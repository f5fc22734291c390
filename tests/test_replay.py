"""``rigctl replay``: recorded lockstep, real-time and re-armed runs replay bit for bit; an
altered weight is caught at its first divergence; the frames export to python-can logs
that python-can and cantools read back."""

import itertools
import subprocess
import sys
from collections import Counter

import can
import cantools
import pytest
from mcap.reader import make_reader

from drivers.codec import DEFAULT_DBC, load_database
from rigctl.cli import main
from rigctl.params import load_scenario
from rigctl.recording.reader import RecordingError, read_recording, recorded_scenario
from rigctl.recording.writer import McapSink
from rigctl.replay import replay

from .test_telemetry_mcap import ROOT, assert_rerun_finds_no_issue, short_scenario
from .virtual_bus import run_over_virtual_bus

pytestmark = pytest.mark.realtime


def record(tmp_path, *, lockstep, duration_s, extra_toml="", rearm=None):
    path = short_scenario(tmp_path, duration_s)
    if extra_toml:
        path.write_text(path.read_text() + extra_toml)
    scenario = load_scenario(path)
    sink = McapSink(tmp_path / "run.mcap", scenario, lockstep=lockstep)
    loop, _, outcome, _ = run_over_virtual_bus(scenario, sink, lockstep=lockstep, rearm=rearm)
    sink.close()
    assert outcome.exit_code == 0, outcome.message
    return tmp_path / "run.mcap", loop


def rigctl_replay(*args):
    return subprocess.run([sys.executable, "-m", "rigctl.cli", "replay", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    return record(tmp_path_factory.mktemp("lockstep"), lockstep=True, duration_s=10.0)


def test_lockstep_recording_replays_bit_exact(lockstep_run):
    path, _ = lockstep_run
    out = rigctl_replay(path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (
        "(short, lockstep): 200 ticks bit-exact: 7600 values and 400 command frames" in out.stdout
    )


def test_realtime_recording_replays_bit_exact(tmp_path):
    """...and Rerun's checker finds no issue in it (frames published at their bus time)."""
    path, _ = record(tmp_path, lockstep=False, duration_s=4.0)
    result = replay(read_recording(path))
    assert result.exit_code == 0, result.report()
    assert (result.ticks, result.frames, result.mode) == (80, 160, "real time")
    signals = ("DP_SENSOR", "OMEGA_M_SENSOR", "PUMP_DRIVE_SPEED", "SERVO_P_CMD", "SERVO_M_CMD",
               "RIGCTL_HEARTBEAT", "RIG_STATUS")  # fmt: skip
    topics = {"/can/rx", "/can/tx", "/control/tick", "/scheduler", "/safety/state", "/log"}
    assert_rerun_finds_no_issue(path, topics | {f"/can/signals/{n}" for n in signals})


def test_a_rearmed_run_replays_bit_exact(tmp_path):
    """Δp frames dropped for 0.5 s: SAFE_STOP; re-armed once the samples are back. The
    ticks in between have no record; the replay continues with the loop's new controller."""
    asked = iter(range(10_000))
    path, loop = record(
        tmp_path, lockstep=False, duration_s=5.0,
        extra_toml='[[fault]]\nname = "drop"\ntarget = "DP_SENSOR"\nstart_s = 1.5\nduration_s = 0.5\n',
        rearm=lambda: next(asked) == 20,
    )  # fmt: skip
    assert [c.new.name for c in loop.transitions][2:6] == ["SAFE_STOP", "ARMED", "RUNNING",
                                                           "SAFE_STOP"]  # fmt: skip
    rec = read_recording(path)
    assert len(rec.ticks) < 100  # the safe-stop ticks have no record
    result = replay(rec)
    assert result.exit_code == 0, result.report()
    assert (result.ticks, result.segments, result.frames) == (len(rec.ticks), 2, 2 * len(rec.ticks))


def test_an_altered_weight_fails_at_its_first_divergence(lockstep_run, tmp_path):
    path, _ = lockstep_run
    scenario = recorded_scenario(read_recording(path))
    controller = (path.parent / "configs" / "controller.toml").read_text()
    old = f"dev_alpha_p = {scenario.controller.dev_alpha_p}"
    assert old in controller
    altered = tmp_path / "altered.toml"
    altered.write_text(
        controller.replace(old, f"dev_alpha_p = {scenario.controller.dev_alpha_p * 1.01}")
    )
    out = rigctl_replay(path, "--weights", altered)
    assert out.returncode == 1
    assert "DIVERGED at tick 0, k_w[0]: recorded " in out.stdout  # the gain, before any u
    assert "rigctl replay: error: tick 0, k_w[0]" in out.stderr
    assert f"controller weights from {altered}" in out.stdout
    # the unaltered file replays: the override itself changes nothing
    assert (
        rigctl_replay(path, "--weights", path.parent / "configs" / "controller.toml").returncode
        == 0
    )


@pytest.mark.parametrize("suffix", [".asc", ".log"])
def test_export_reads_back_with_python_can_and_cantools(lockstep_run, tmp_path, suffix):
    path, _ = lockstep_run
    rec = read_recording(path)
    out = tmp_path / f"frames{suffix}"
    assert main(["replay", str(path), "--export", str(out)]) == 0
    frames = list(can.LogReader(out))
    summary = rec.metadata["rigctl.summary"]
    assert len(frames) == len(rec.frames) == int(summary["frames_rx"]) + int(summary["frames_tx"])
    db = cantools.database.load_file(DEFAULT_DBC)  # the DBC read by cantools itself
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [
        (f.message.arbitration_id, bytes(f.message.data)) for f in rec.frames
    ]
    assert [m.is_rx for m in frames] == [f.direction == "rx" for f in rec.frames]
    servo_p = [db.decode_message(m.arbitration_id, m.data)["U_P_V"]
               for m in frames if m.arbitration_id == db.get_message_by_name("SERVO_P_CMD").frame_id]  # fmt: skip
    assert servo_p[:-1] == [t["u_p_sent_v"] for t in rec.ticks]  # then the safe stop's 0 V
    assert all(b.timestamp >= a.timestamp for a, b in itertools.pairwise(frames))


def test_a_sim_recording_has_every_frame_and_replays_and_exports(tmp_path):
    """`rigctl sim --record` runs through the runtime and the rig on an in-memory bus: the
    frames a run over the bus would carry, the same numbers as the plain sim (its report
    line), a bit-exact replay, and an export on the channel ``sim``."""
    scenario = short_scenario(tmp_path, 3.0)
    sim = [sys.executable, "-m", "rigctl.cli", "sim", str(scenario)]
    runs = ((), ("--record", str(tmp_path / "sim.mcap")))
    out = [
        subprocess.run([*sim, *extra], cwd=ROOT, capture_output=True, text=True, timeout=120)
        for extra in runs
    ]
    for o in out:
        assert o.returncode == 0, o.stdout + o.stderr
    plain, recorded = (o.stdout.split(", ρ_max")[0] for o in out)
    assert plain == recorded  # the errors to the printed digit; the speed differs
    rec = read_recording(tmp_path / "sim.mcap")
    ticks = len(rec.ticks)
    names = Counter(load_database().get_message_by_frame_id(f.message.arbitration_id).name
                    for f in rec.frames)  # fmt: skip
    for name in ("DP_SENSOR", "OMEGA_M_SENSOR", "SERVO_P_CMD", "SERVO_M_CMD", "LOCKSTEP_SYNC"):
        assert names[name] >= ticks == 60, names
    assert rigctl_replay(tmp_path / "sim.mcap").returncode == 0
    assert main(["replay", str(tmp_path / "sim.mcap"), "--export", str(tmp_path / "s.log")]) == 0
    exported = list(can.LogReader(tmp_path / "s.log"))
    assert len(exported) == len(rec.frames) and {m.channel for m in exported} == {"sim"}
    signals = {f"/can/signals/{n}" for n in names}
    topics = {"/can/rx", "/can/tx", "/control/tick", "/scheduler", "/safety/state", "/log"}
    assert_rerun_finds_no_issue(tmp_path / "sim.mcap", topics | signals)
    with open(tmp_path / "sim.mcap", "rb") as f:  # the recording spans the scenario's 3 s
        stamps = [
            m.log_time for _, c, m in make_reader(f).iter_messages() if c.topic == "/scheduler"
        ]
    assert (stamps[-1] - stamps[0]) / 1e9 == pytest.approx(3.0 - 0.05)


def test_missing_ticks_stop_the_replay_with_a_clear_error(lockstep_run):
    path, _ = lockstep_run
    rec = read_recording(path)
    rec.ticks = [t for t in rec.ticks if t["tick"] not in (57, 58)]  # dropped under overload
    result = replay(rec)
    assert result.exit_code == 2 and result.ticks == 57
    assert "ticks 57..58 are missing from the recording" in result.report()


def test_unusable_files_are_clear_errors(lockstep_run, tmp_path):
    path, _ = lockstep_run
    (tmp_path / "text.mcap").write_text("not a recording")
    for bad, message in (
        (tmp_path / "none.mcap", "No such file or directory"),
        (tmp_path / "text.mcap", "not an MCAP file"),
    ):
        out = rigctl_replay(bad)
        assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
    rec = read_recording(path)
    rec.metadata["rigctl.config"] = {"../../escape.toml": ""}
    with pytest.raises(
        RecordingError, match=r"'\.\./\.\./escape\.toml' leaves the recording's tree"
    ):
        replay(rec)
    rec = read_recording(path)
    run = dict(rec.metadata["rigctl.run"])
    rec.metadata["rigctl.run"] = run | {"resolved_config": run["resolved_config"].replace(
        '"seed": 1', '"seed": 7')}  # fmt: skip
    with pytest.raises(RecordingError, match=r"rebuild another scenario .*seed: recorded 7"):
        replay(rec)


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_a_bus_capture_replays_bit_exact_against_its_scenario(lockstep_run, tmp_path, suffix):
    """A candump log or BLF capture holds only frames: with --scenario, each tick's newest
    samples before its SERVO_P_CMD give the commands it sent, to the last bit."""
    path, _ = lockstep_run
    capture = tmp_path / f"capture{suffix}"
    assert main(["export", str(path), "--to", str(capture)]) == 0
    scenario = path.parent / "configs" / "scenarios" / "short.toml"
    out = rigctl_replay(capture, "--scenario", scenario)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "(short, capture, lockstep): 200 ticks bit-exact: 0 values and 400 command frames" in (
        out.stdout
    )


def test_a_capture_whose_command_differs_diverges_at_that_tick(lockstep_run, tmp_path):
    path, _ = lockstep_run
    capture = tmp_path / "capture.log"
    assert main(["export", str(path), "--to", str(capture)]) == 0
    lines = capture.read_text().splitlines()
    servo_p = [i for i, line in enumerate(lines) if " 200#" in line]
    i = servo_p[57]  # tick 57's SERVO_P_CMD: U_P_V's low byte (bytes 2-3) off by one mV
    head, data = lines[i].rsplit("#", 1)
    lines[i] = f"{head}#{data[:4]}{(int(data[4:6], 16) ^ 1):02X}{data[6:]}"
    capture.write_text("\n".join(lines) + "\n")
    out = rigctl_replay(capture, "--scenario", path.parent / "configs" / "scenarios" / "short.toml")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "DIVERGED at tick 57, SERVO_P_CMD.U_P_V (frame)" in out.stdout


def test_a_capture_without_a_scenario_is_refused(lockstep_run, tmp_path):
    path, _ = lockstep_run
    capture = tmp_path / "capture.log"
    assert main(["export", str(path), "--to", str(capture)]) == 0
    out = rigctl_replay(capture)
    assert out.returncode == 2
    assert f"{capture}: a bus capture holds no scenario: give --scenario" in out.stderr
