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

import pytest

from rigctl.runtime.safety import Cause, SafetyState

from ..conftest import SCENARIOS
from ..processes import ROOT
from .test_can_runtime import Candump

pytestmark = pytest.mark.vcan
BUS = "socketcan:vcan0"
SCENARIO = SCENARIOS / "paper_30s.toml"
T_S = 0.05
FAULT_TICK, FAULT_TICKS = 80, 40  # at 4 s, for 2 s
STUCK_FRAMES = 25  # configs/controller.toml [safety]; one sample a tick in lockstep


def results_file() -> Path:
    out = Path(os.environ.get("VCAN_RESULTS", ROOT / ".vcan-out"))
    out.mkdir(parents=True, exist_ok=True)
    return out / "faults.jsonl"


def run_fault(tmp_path, spec):
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("rig", "ctl")}  # noqa: SIM115
    common = ["--bus", BUS, "--scenario", str(SCENARIO), "--lockstep"]
    with Candump(tmp_path / "bus.log") as dump:
        rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", *common, "--fault", spec],
                               cwd=ROOT, stdout=logs["rig"], stderr=subprocess.STDOUT)  # fmt: skip
        ctl = subprocess.run([sys.executable, "-m", "rigctl.cli", "run", *common, "--rig-timeout",
                              "60"], cwd=ROOT, stdout=logs["ctl"], stderr=subprocess.STDOUT,
                             timeout=600)  # fmt: skip
        if ctl.returncode != 0:  # the controller stopped early: the rig waits for its sync
            rig.send_signal(signal.SIGTERM)
        rig.wait(60)  # after a complete scenario the lockstep rig ends by itself
    for f in logs.values():
        f.close()
    texts = {name: (tmp_path / f"{name}.log").read_text() for name in logs}
    return rig.returncode, ctl.returncode, dump.frames(), texts["rig"], texts["ctl"]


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
def test_fault_on_vcan(tmp_path, spec, cause, max_ticks):
    rig_code, ctl_code, frames, rig_text, ctl_text = run_fault(
        tmp_path, f"{spec}@{FAULT_TICK * T_S}+{FAULT_TICKS * T_S}"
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


def test_babbling_node_on_vcan(tmp_path):
    """A flood of junk frames on the Δp id: rejected and counted, the loop runs to the end."""
    rig_code, ctl_code, _, rig_text, ctl_text = run_fault(
        tmp_path, f"babble:DP_SENSOR@{FAULT_TICK * T_S}+1"
    )
    assert "Traceback" not in rig_text + ctl_text
    bad = int(re.search(r"bad frames (\d+)", ctl_text).group(1))
    record({"fault": "babble:DP_SENSOR", "cause": Cause(ctl_code).name, "exit_code": ctl_code,
            "bad_frames_rejected": bad})  # fmt: skip
    assert rig_code == 0 and ctl_code == 0, ctl_text
    assert bad >= 300  # 20 junk frames a tick for 20 ticks


def test_bus_loss_on_vcan(tmp_path):
    """`ip link set vcan0 down` for 2 s: the controller's next frame fails, one clear line,
    SAFE_STOP, exit code BUS_ERROR; nothing crashed, the rig brought the link back."""
    rig_code, ctl_code, _, rig_text, ctl_text = run_fault(
        tmp_path, f"bus_loss@{FAULT_TICK * T_S}+2"
    )
    assert "Traceback" not in rig_text + ctl_text, rig_text + ctl_text
    assert rig_code == 0, rig_text
    assert ctl_code == Cause.BUS_ERROR, ctl_text
    m = re.search(r"BUS_ERROR at tick (\d+): (send of \w+|receive) failed", ctl_text)
    assert m, ctl_text
    assert "interface up" in rig_text
    record({"fault": "bus_loss", "cause": "BUS_ERROR", "exit_code": ctl_code,
            "ticks_to_safe_stop": int(m.group(1)) - FAULT_TICK})  # fmt: skip
    assert int(m.group(1)) - FAULT_TICK <= 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_puts_safe_commands_on_the_bus_before_exit(tmp_path, sig):
    common = ["--bus", BUS, "--scenario", str(SCENARIO), "--lockstep"]
    with Candump(tmp_path / "bus.log") as dump:
        rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", *common], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        ctl = subprocess.Popen([sys.executable, "-m", "rigctl.cli", "run", *common, "--rig-timeout",
                                "60"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)  # fmt: skip
        line = ""
        while "on socketcan:vcan0" not in line:  # the loop has started
            line = ctl.stdout.readline()
            assert line, "controller ended early"
        time.sleep(3.0)
        ctl.send_signal(sig)
        text = line + ctl.communicate(timeout=120)[0]
        rig.send_signal(signal.SIGTERM)
        rig.wait(60)
    assert ctl.returncode == 128 + sig and "stopped on request" in text, text
    frames = dump.frames()
    hb = [f for _, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    assert hb[-1].values["HB_STATE"] == SafetyState.SAFE_STOP
    assert [f for _, f in frames if f.name == "SERVO_P_CMD"][-1].values["U_P_V"] == 0.0
