"""Every named fault on a real vcan0 (through scripts/vcan-run): ticks from the fault to
SAFE_STOP, the commands after it, and that nothing crashed. Each test appends its figures
to $VCAN_RESULTS/faults.jsonl (the table in the README is made from it)."""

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
FAULT_AT_S, FAULT_FOR_S = 4.0, 2.0
T_S = 0.05


def results_file() -> Path:
    out = Path(os.environ.get("VCAN_RESULTS", ROOT / ".vcan-out"))
    out.mkdir(parents=True, exist_ok=True)
    return out / "faults.jsonl"


def start(argv, log):
    return subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


def run_fault(tmp_path, spec, *controller_args, rearm_after_s=None):
    rig_log, ctl_log = open(tmp_path / "rig.log", "w"), open(tmp_path / "ctl.log", "w")  # noqa: SIM115
    with Candump(tmp_path / "bus.log") as dump:
        rig = start(["virtual_rig.cli", "--bus", BUS, "--scenario", str(SCENARIO), "--fault",
                     spec], rig_log)  # fmt: skip
        ctl = start(["rigctl.cli", "run", "--bus", BUS, "--scenario", str(SCENARIO),
                     "--rig-timeout", "60", *controller_args], ctl_log)  # fmt: skip
        if rearm_after_s is not None:
            time.sleep(rearm_after_s)
            ctl.send_signal(signal.SIGUSR1)
        try:
            ctl.wait(timeout=180)
        finally:
            rig.send_signal(signal.SIGTERM)
            rig.wait(30)
    rig_log.close()
    ctl_log.close()
    return (
        rig.returncode,
        ctl.returncode,
        dump.frames(),
        (tmp_path / "rig.log").read_text(),
        (tmp_path / "ctl.log").read_text(),
    )


def fault_start(rig_text, name):
    m = re.search(rf"fault {name} active from ([\d.]+)", rig_text)
    assert m, rig_text
    return float(m.group(1))


def record(row):
    with open(results_file(), "a") as f:
        f.write(json.dumps(row) + "\n")


@pytest.mark.parametrize(
    ("spec", "cause"),
    [
        ("drop:DP_SENSOR", Cause.RIG_LOST),
        ("delay:OMEGA_M_SENSOR", Cause.RIG_LOST),
        ("freeze:DP_SENSOR", Cause.RIG_LOST),
        ("corrupt_crc:PUMP_DRIVE_SPEED", Cause.RIG_LOST),
        ("corrupt_payload:DP_SENSOR", Cause.RIG_LOST),
        ("out_of_range:OMEGA_M_SENSOR", Cause.RIG_LOST),
        ("stuck:DP_SENSOR", Cause.SENSOR_STUCK),
        ("bus_loss", Cause.BUS_ERROR),
    ],
)
def test_fault_on_vcan(tmp_path, spec, cause):
    name = spec.split(":")[0]
    rig_code, ctl_code, frames, rig_text, ctl_text = run_fault(
        tmp_path, f"{spec}@{FAULT_AT_S}+{FAULT_FOR_S}"
    )
    assert "Traceback" not in rig_text + ctl_text, rig_text + ctl_text
    assert rig_code == 0, rig_text
    assert ctl_code == cause, ctl_text
    t_fault = fault_start(rig_text, name)
    hb = [(ts, f) for ts, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    t_safe = min(ts for ts, f in hb if f.values["HB_STATE"] == SafetyState.SAFE_STOP)
    ticks = (t_safe - t_fault) / T_S
    after = [f for ts, f in frames if ts >= t_safe and f.name in ("SERVO_P_CMD", "SERVO_M_CMD")]
    u_p_after = [f.values["U_P_V"] for f in after if f.name == "SERVO_P_CMD"]
    u_m_after = [f.values["U_M_V"] for f in after if f.name == "SERVO_M_CMD"]
    record({"fault": spec, "cause": cause.name, "exit_code": ctl_code,
            "ticks_to_safe_stop": round(ticks, 2), "u_p_after_v": u_p_after,
            "u_m_after_v": u_m_after})  # fmt: skip
    limit = 6 if name == "stuck" else 2  # stuck: 25 equal frames = 5 ticks, plus phase
    assert 0 < ticks <= limit + 0.5
    if name != "bus_loss":  # with the link down nothing can be sent: the amplifiers time out
        assert u_p_after and all(u == 0.0 for u in u_p_after)
        assert u_m_after and all(0.0 < u <= 10.0 for u in u_m_after)  # holding the angle


def test_babbling_node_on_vcan(tmp_path):
    rig_code, ctl_code, frames, rig_text, ctl_text = run_fault(
        tmp_path, f"babble:DP_SENSOR@{FAULT_AT_S}+1"
    )
    assert "Traceback" not in rig_text + ctl_text
    m = re.search(r"bad frames (\d+)", ctl_text)
    bad = int(m.group(1)) if m else -1
    states = {f.values["HB_STATE"] for _, f in frames if f.name == "RIGCTL_HEARTBEAT"}
    record({"fault": "babble:DP_SENSOR", "cause": Cause(ctl_code).name, "exit_code": ctl_code,
            "bad_frames_rejected": bad, "safe_stop": SafetyState.SAFE_STOP in states and ctl_code != 0})  # fmt: skip
    assert rig_code == 0
    assert ctl_code in (Cause.NONE, Cause.RIG_LOST)  # survives, or stops safely if starved
    assert bad >= 500


def test_bus_loss_waits_for_rearm(tmp_path):
    """With --wait-rearm the runtime neither exits nor spins while the link is down: it
    holds SAFE_STOP (heartbeats at 20 Hz once the link is back), and re-arms on SIGUSR1."""
    rearm_at = FAULT_AT_S + FAULT_FOR_S + 6.0  # after the link is back (start-up included)
    rig_code, ctl_code, frames, rig_text, ctl_text = run_fault(
        tmp_path, f"bus_loss@{FAULT_AT_S}+{FAULT_FOR_S}", "--wait-rearm", rearm_after_s=rearm_at
    )
    assert "Traceback" not in rig_text + ctl_text, ctl_text
    assert rig_code == 0, rig_text
    assert ctl_code == 0, ctl_text  # re-armed and finished the scenario
    states = [int(f.values["HB_STATE"]) for _, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    first_safe = states.index(SafetyState.SAFE_STOP)
    assert SafetyState.RUNNING in states[first_safe:]  # running again after the re-arm
    safe_run = states[first_safe:].index(SafetyState.RUNNING)
    record({"fault": "bus_loss (--wait-rearm)", "cause": "BUS_ERROR, re-armed",
            "exit_code": ctl_code, "safe_stop_heartbeats_before_rearm": safe_run})  # fmt: skip
    assert safe_run >= 20  # at least a second of SAFE_STOP heartbeats, one per tick


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_puts_safe_commands_on_the_bus_before_exit(tmp_path, sig):
    rig_log, ctl_log = open(tmp_path / "rig.log", "w"), open(tmp_path / "ctl.log", "w")  # noqa: SIM115
    with Candump(tmp_path / "bus.log") as dump:
        rig = start(["virtual_rig.cli", "--bus", BUS, "--scenario", str(SCENARIO)], rig_log)
        ctl = start(["rigctl.cli", "run", "--bus", BUS, "--scenario", str(SCENARIO),
                     "--rig-timeout", "60"], ctl_log)  # fmt: skip
        time.sleep(12.0)  # start-up in the guest, then a few seconds of running
        ctl.send_signal(sig)
        ctl.wait(60)
        rig.send_signal(signal.SIGTERM)
        rig.wait(30)
    ctl_log.close()
    rig_log.close()
    text = (tmp_path / "ctl.log").read_text()
    assert ctl.returncode == 0 and "stopped on request" in text, text
    frames = dump.frames()
    hb = [f for _, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    assert hb[-1].values["HB_STATE"] == SafetyState.SAFE_STOP
    assert [f for _, f in frames if f.name == "SERVO_P_CMD"][-1].values["U_P_V"] == 0.0
