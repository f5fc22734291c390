"""Every named fault on a real vcan0 (through scripts/vcan-run), in lockstep: the rig
injects at the fault's tick, and the ticks from the fault to SAFE_STOP are counted exactly
from the heartbeats candump logged, with the commands after it, and that nothing crashed.
(The guest cannot hold 20 Hz; the same faults run in real time on the host:
tests/test_faults.py.) Each test appends its figures to $VCAN_RESULTS/faults.jsonl."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers.codec import FrameCodec, FrameError
from rigctl.runtime.monitor import MonitorLimits
from rigctl.runtime.safety import Cause, SafetyState
from virtual_rig.nodes import LOCKSTEP_SILENCE_TIMEOUT_S

from ..conftest import SCENARIOS
from ..processes import ROOT
from .test_can_runtime import Candump, paper_cut_to

pytestmark = pytest.mark.vcan
BUS = "socketcan:vcan0"
SCENARIO = SCENARIOS / "paper_30s.toml"
T_S = 0.05
FAULT_TICK, FAULT_TICKS = 80, 40  # at 4 s, for 2 s
# the slowest stop comes 25 ticks after the fault; a run that does not stop ends at 160
# ticks, exit 0, which fails the test
FAULT_RUN_S = 8.0
SIGNAL_AT_TICK = 40  # the signal tests' stop request, in paper_30s's 600 ticks
STUCK_FRAMES = 25  # configs/controller.toml [safety]; one sample a tick in lockstep


def results_file() -> Path:
    out = Path(os.environ.get("VCAN_RESULTS", ROOT / ".vcan-out"))
    out.mkdir(parents=True, exist_ok=True)
    return out / "faults.jsonl"


@pytest.fixture
def fault_scenario(tmp_configs):
    return paper_cut_to(tmp_configs, FAULT_RUN_S)


def run_fault(tmp_path, scenario, *specs):
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("rig", "ctl")}  # noqa: SIM115
    common = ["--bus", BUS, "--scenario", str(scenario), "--lockstep"]
    with Candump(tmp_path / "bus.log") as dump:
        faults = [arg for spec in specs for arg in ("--fault", spec)]
        rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", *common, *faults],
                               cwd=ROOT, stdout=logs["rig"], stderr=subprocess.STDOUT)  # fmt: skip
        ctl = subprocess.run([sys.executable, "-m", "rigctl.cli", "run", *common, "--rig-timeout",
                              "60"], cwd=ROOT, stdout=logs["ctl"], stderr=subprocess.STDOUT,
                             timeout=600)  # fmt: skip
        end_rig(rig)
    for f in logs.values():
        f.close()
    texts = {name: (tmp_path / f"{name}.log").read_text() for name in logs}
    return rig.returncode, ctl.returncode, dump.frames(), texts["rig"], texts["ctl"]


def end_rig(rig):
    """The lockstep rig ends by itself: after the scenario, the controller's SAFE_STOP
    heartbeat or its silence timeout; one still running after 20 s is told to."""
    try:
        rig.wait(20)
    except subprocess.TimeoutExpired:
        rig.send_signal(signal.SIGTERM)
        rig.wait(60)


def record(row):
    with open(results_file(), "a") as f:
        f.write(json.dumps(row) + "\n")


@pytest.mark.parametrize(
    ("spec", "cause", "max_ticks"),
    [
        ("drop:DP_SENSOR", Cause.RIG_LOST, 2),
        ("delay:OMEGA_M_SENSOR", Cause.RIG_LOST, 2),
        ("freeze:DP_SENSOR", Cause.RIG_LOST, 2),
        ("corrupt_crc:PUMP_DRIVE_SPEED", Cause.RIG_LOST, 2),
        ("corrupt_payload:DP_SENSOR", Cause.RIG_LOST, 2),
        ("out_of_range:OMEGA_M_SENSOR", Cause.RIG_LOST, 2),
        ("stuck:DP_SENSOR", Cause.SENSOR_STUCK, STUCK_FRAMES),
    ],
)
def test_fault_on_vcan(tmp_path, fault_scenario, spec, cause, max_ticks):
    rig_code, ctl_code, frames, rig_text, ctl_text = run_fault(
        tmp_path, fault_scenario, f"{spec}@{FAULT_TICK * T_S}+{FAULT_TICKS * T_S}"
    )
    assert "Traceback" not in rig_text + ctl_text, rig_text + ctl_text
    assert rig_code == 0, rig_text
    assert ctl_code == cause, ctl_text
    hb = [f for _, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    safe = next(f for f in hb if f.values["HB_STATE"] == SafetyState.SAFE_STOP)
    assert safe.values["HB_FAULT"] == cause
    ticks = int(safe.values["HB_TICK"]) - FAULT_TICK
    i_safe = next(i for i, (_, f) in enumerate(frames) if f is safe)
    after = [f for _, f in frames[i_safe - 2 :] if f.name in ("SERVO_P_CMD", "SERVO_M_CMD")]
    u_p = [f.values["U_P_V"] for f in after if f.name == "SERVO_P_CMD"]
    u_m = [f.values["U_M_V"] for f in after if f.name == "SERVO_M_CMD"]
    record({"fault": spec, "cause": cause.name, "exit_code": ctl_code, "ticks_to_safe_stop": ticks,
            "u_p_after_v": u_p[-1], "u_m_after_v": u_m[-1]})  # fmt: skip
    assert 0 <= ticks <= max_ticks
    assert u_p[-1] == 0.0  # the swashplate to neutral
    assert 0.0 < u_m[-1] <= 10.0  # the motor holding its angle


def test_babbling_node_on_vcan(tmp_path, fault_scenario):
    """A flood of junk frames on the Δp id: rejected and counted, the loop runs to the end."""
    rig_code, ctl_code, _, rig_text, ctl_text = run_fault(
        tmp_path, fault_scenario, f"babble:DP_SENSOR@{FAULT_TICK * T_S}+1"
    )
    assert "Traceback" not in rig_text + ctl_text
    bad = int(re.search(r"bad frames (\d+)", ctl_text).group(1))
    record({"fault": "babble:DP_SENSOR", "cause": Cause(ctl_code).name, "exit_code": ctl_code,
            "bad_frames_rejected": bad})  # fmt: skip
    assert rig_code == 0 and ctl_code == 0, ctl_text
    assert bad >= 300  # 20 junk frames a tick for 20 ticks


def test_bus_loss_on_vcan(tmp_path, fault_scenario):
    """`ip link set vcan0 down` for 2 s: the controller's next frame fails, one clear line,
    SAFE_STOP, exit code BUS_ERROR; nothing crashed, the rig brought the link back. The
    controller's SAFE_STOP heartbeat went out while the link was down, so the rig ends on
    its silence timeout (exit 3, one line saying so) after the link is up, not before."""
    rig_code, ctl_code, _, rig_text, ctl_text = run_fault(
        tmp_path, fault_scenario, f"bus_loss@{FAULT_TICK * T_S}+2"
    )
    assert "Traceback" not in rig_text + ctl_text, rig_text + ctl_text
    assert ctl_code == Cause.BUS_ERROR, ctl_text
    m = re.search(r"BUS_ERROR at tick (\d+): (send of \w+|receive) failed", ctl_text)
    assert m, ctl_text
    silent = f"lockstep: no frame from the controller for {LOCKSTEP_SILENCE_TIMEOUT_S:g} s"
    assert rig_code == 3 and silent in rig_text, rig_text
    assert rig_text.index("interface up") < rig_text.index(silent), rig_text
    record({"fault": "bus_loss", "cause": "BUS_ERROR", "exit_code": ctl_code,
            "ticks_to_safe_stop": int(m.group(1)) - FAULT_TICK})  # fmt: skip
    assert int(m.group(1)) - FAULT_TICK <= 1


def wait_for_heartbeat(tick, ctl, timeout_s=300.0):
    """Until the controller's heartbeat on vcan0 says ``tick``: a point in the run counted
    in ticks, not seconds (lockstep is ~20x slower than real time in the guest and ~40x
    faster on a host with vcan, where paper_30s ends within a second)."""
    codec = FrameCodec()
    heartbeat_id = codec.db.get_message_by_name("RIGCTL_HEARTBEAT").frame_id
    deadline = time.monotonic() + timeout_s
    with can.Bus(interface="socketcan", channel="vcan0",
                 can_filters=[{"can_id": heartbeat_id, "can_mask": 0x7FF}]) as bus:  # fmt: skip
        while time.monotonic() < deadline:
            assert ctl.poll() is None, "controller ended early"
            msg = bus.recv(timeout=0.5)
            if msg is not None and codec.decode(msg).values["HB_TICK"] >= tick:
                return
    raise AssertionError(f"no heartbeat of tick {tick} within {timeout_s:g} s")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_puts_safe_commands_on_the_bus_before_exit(tmp_path, sig):
    common = ["--bus", BUS, "--scenario", str(SCENARIO), "--lockstep"]
    with Candump(tmp_path / "bus.log") as dump:
        rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", *common], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        with open(tmp_path / "ctl.log", "w") as log:
            ctl = subprocess.Popen([sys.executable, "-m", "rigctl.cli", "run", *common,
                                    "--rig-timeout", "60"], cwd=ROOT, stdout=log,
                                   stderr=subprocess.STDOUT)  # fmt: skip
            wait_for_heartbeat(SIGNAL_AT_TICK, ctl)
            ctl.send_signal(sig)
            ctl.wait(timeout=120)
        text = (tmp_path / "ctl.log").read_text()
        end_rig(rig)
    assert ctl.returncode == 128 + sig and "stopped on request" in text, text
    frames = dump.frames()
    hb = [f for _, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    assert hb[-1].values["HB_STATE"] == SafetyState.SAFE_STOP
    assert [f for _, f in frames if f.name == "SERVO_P_CMD"][-1].values["U_P_V"] == 0.0


SPOOFER = """
import sys, time, can
from drivers.codec import FrameCodec, FrameError
from rigctl.runtime.monitor import MonitorLimits
name, signal, value, from_tick = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
codec = FrameCodec()
for _ in range(7):  # a node that has been counting for a while
    codec.encode(name, {signal: value})
heartbeat = codec.db.get_message_by_name("RIGCTL_HEARTBEAT")
bus = can.Bus(interface="socketcan", channel="vcan0")
print("ready", flush=True)
while True:  # until the controller's heartbeat reaches the tick to start at
    m = bus.recv(1.0)
    if m is not None and m.arbitration_id == heartbeat.frame_id:
        if heartbeat.decode(m.data)["HB_TICK"] >= from_tick:
            break
for _ in range(100):
    bus.send(codec.encode(name, {signal: value}))
    time.sleep(0.01)
bus.shutdown()
"""


@pytest.mark.parametrize(
    ("name", "signal", "value"),
    [("SERVO_P_CMD", "U_P_V", 9.876), ("DP_SENSOR", "DP_PA", 3.0e7)],
)
def test_spoofed_frames_with_valid_crcs_on_vcan(tmp_path, fault_scenario, name, signal, value):
    """Another node sends frames with the id of a command (or of a sensor) and a valid CRC
    from tick 80: the controller stops with SECOND_SENDER at the tick that reads the
    evidence, or the one after, the safe values on the bus.

    The evidence is one frame with a command's id (the controller sends those itself), or
    the ``sequence_breaks``-th alive-counter break of a sensor's id: when that comes is up
    to the spoofer, which shares the guest's one vCPU with the rig, the controller and
    candump (a tick in which it did not run brings no break), so the ticks are counted from
    it, as the controller's own FrameCodec finds it in candump's log. The bound: a frame
    logged after tick k's heartbeat is read at tick k + 1, or at k + 2 when it came while
    tick k + 1 was already past its read."""
    spoof = subprocess.Popen([sys.executable, "-c", SPOOFER, name, signal, str(value),
                              str(FAULT_TICK)], cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert spoof.stdout.readline().strip() == "ready"
    rig_code, ctl_code, _, rig_text, ctl_text = run_fault(tmp_path, fault_scenario)
    spoof.kill()
    spoof.wait(10)
    assert "Traceback" not in rig_text + ctl_text, rig_text + ctl_text
    assert rig_code == 0, rig_text
    assert ctl_code == Cause.SECOND_SENDER, ctl_text
    assert f"{name} (0x" in ctl_text
    codec = FrameCodec()
    spoof_id, hb = codec.db.get_message_by_name(name).frame_id, codec.db.get_message_by_name(
        "RIGCTL_HEARTBEAT")  # fmt: skip
    is_command = name.startswith("SERVO_")
    last_tick, first_spoof_tick, evidence_tick, safe_tick, breaks = None, None, None, None, 0
    for m in can.LogReader(str(tmp_path / "bus.log")):
        if m.arbitration_id == hb.frame_id:
            values = hb.decode(m.data, decode_choices=False)
            last_tick = values["HB_TICK"]
            if values["HB_STATE"] == SafetyState.SAFE_STOP and safe_tick is None:
                assert values["HB_FAULT"] == Cause.SECOND_SENDER
                safe_tick = last_tick
        elif m.arbitration_id == spoof_id and safe_tick is None:
            spoofed = codec.db.decode_message(spoof_id, m.data)[signal] == pytest.approx(value)
            if spoofed and first_spoof_tick is None:
                first_spoof_tick = last_tick
            if is_command:
                breaks += spoofed
            else:
                try:
                    codec.decode(m)
                except FrameError as exc:
                    breaks += exc.sequence
            if evidence_tick is None and breaks == (1 if is_command else
                                                    MonitorLimits.sequence_breaks):  # fmt: skip
                evidence_tick = last_tick
    assert None not in (first_spoof_tick, evidence_tick, safe_tick), (first_spoof_tick,
                                                                       evidence_tick, safe_tick)  # fmt: skip
    record({"fault": f"spoofed {name}", "cause": "SECOND_SENDER", "exit_code": ctl_code,
            "ticks_to_safe_stop": safe_tick - first_spoof_tick,
            "ticks_from_evidence": safe_tick - evidence_tick})  # fmt: skip
    assert 1 <= safe_tick - evidence_tick <= 2
