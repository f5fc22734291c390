"""The runtime on a real SocketCAN vcan0 (run through scripts/vcan-run): lockstep equals
`rigctl sim`, real time tracks, a killed rig is noticed, and candump -L, an independent
observer on the bus, sees the frames, cycle times and values the runtime reported."""

import json
import os
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from drivers.codec import FrameCodec
from rigctl.params import load_scenario
from rigctl.sim import TIMING_KEYS, report, simulate

from ..conftest import SCENARIOS
from ..processes import ROOT, merged_result, rig_and_controller_script, run

pytestmark = pytest.mark.vcan
BUS = "socketcan:vcan0"
SCENARIO = SCENARIOS / "paper_30s.toml"


class Candump:
    """can-utils' candump -L on vcan0, for the duration of a with-block."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        self.out = open(self.path, "w")
        self.proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=self.out)
        time.sleep(0.5)  # candump binds before the first frame
        return self

    def __exit__(self, *exc):
        time.sleep(0.3)
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(10)
        self.out.close()

    def frames(self):
        """(timestamp, checked frame) of every frame candump logged, via python-can."""
        codec = FrameCodec()
        return [(m.timestamp, codec.decode(m)) for m in can.LogReader(str(self.path))]


def test_lockstep_over_vcan_equals_simulation(tmp_path):
    out = run(["sh", "-c", rig_and_controller_script(BUS, SCENARIO, tmp_path, lockstep=True)], 900)
    assert out.returncode == 0, (tmp_path / "ctl.log").read_text() + (
        tmp_path / "rig.log"
    ).read_text()
    result, _ = merged_result(SCENARIO, tmp_path)

    def text(r):
        return json.dumps(
            {k: v for k, v in report(r).items() if k not in TIMING_KEYS}, sort_keys=True
        )

    assert text(result) == text(simulate(load_scenario(SCENARIO)))


def test_realtime_over_vcan_with_candump(tmp_path):
    """30 s at 20 Hz on vcan0, recorded by candump; then the log is checked against what the
    runtime said. The torque margin is that of the UDP test (tests/test_udp_netns.py)."""
    with Candump(tmp_path / "bus.log") as dump:
        out = run(
            ["sh", "-c", rig_and_controller_script(BUS, SCENARIO, tmp_path, lockstep=False)], 900
        )
    logs = (tmp_path / "ctl.log").read_text() + (tmp_path / "rig.log").read_text()
    assert out.returncode == 0, logs
    result, run_report = merged_result(SCENARIO, tmp_path)
    sc = result.scenario
    stats = run_report["scheduler"]
    print(f"vcan real time: {stats}")
    (tmp_path / "stats.json").write_text(json.dumps(stats))
    assert stats["ticks"] == sc.ticks

    settled = (result.column("t_s") >= 2.0) & ~np.isnan(result.column("tau_true_nm"))
    err = (result.column("tau_true_nm") - result.column("tau_ref_nm"))[settled]
    rt_rms = float(np.sqrt(np.mean(err**2)))
    sim_rms = report(simulate(sc))["torque_rms_error_nm"]
    t = np.arange(2.0, sc.duration_s, 0.01)
    slope_rms = np.sqrt(np.mean(np.gradient([sc.tau_m_ref_nm(x) for x in t], t) ** 2))
    print(f"vcan real time: torque RMS {rt_rms:.3f} N·m (sim {sim_rms:.3f})")
    assert rt_rms <= 1.2 * sim_rms + slope_rms * 0.020

    frames = dump.frames()
    by_name = {}
    for ts, f in frames:
        by_name.setdefault(f.name, []).append((ts, f))
    # the controller's commands on the bus are the ones it logged, tick by tick
    u_p_bus = [f.values["U_P_V"] for _, f in by_name["SERVO_P_CMD"]]
    u_p_log = list(result.column("u_p_v"))
    assert u_p_bus[: len(u_p_log)] == u_p_log
    # and one heartbeat per tick, with the tick index
    assert [int(f.values["HB_TICK"]) for _, f in by_name["RIGCTL_HEARTBEAT"]][: sc.ticks] == list(
        range(sc.ticks)
    )
    # cycle times as in the DBC: commands 50 ms, sensors 10 ms (median, the loop is real time)
    db = FrameCodec().db
    for name in ("SERVO_P_CMD", "DP_SENSOR", "OMEGA_M_SENSOR", "PUMP_DRIVE_SPEED"):
        period_ms = 1e3 * np.median(np.diff([ts for ts, _ in by_name[name]]))
        assert period_ms == pytest.approx(db.get_message_by_name(name).cycle_time, rel=0.15), name
    # the Δp the controller used at each tick was on the bus before it
    dp_bus = {f.values["DP_PA"] for _, f in by_name["DP_SENSOR"]}
    assert set(result.column("dp_meas_pa")) <= dp_bus


def test_killed_rig_is_noticed_and_safe_commands_are_sent(tmp_path):
    py = sys.executable
    with Candump(tmp_path / "bus.log") as dump:
        rig = subprocess.Popen([py, "-m", "virtual_rig.cli", "--bus", BUS, "--scenario", str(SCENARIO)],
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        ctl = subprocess.Popen([py, "-m", "rigctl.cli", "run", "--bus", BUS, "--scenario", str(SCENARIO),
                                "--rig-timeout", "60"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
        # kill the rig once the controller has been running for a while
        codec, seen = FrameCodec(), 0
        with can.Bus(interface="socketcan", channel="vcan0") as spy:
            deadline = time.monotonic() + 120
            while seen < 60 and time.monotonic() < deadline:
                msg = spy.recv(1.0)
                if msg is not None and msg.arbitration_id == codec.frame_id("RIGCTL_HEARTBEAT"):
                    seen += 1
        os.kill(rig.pid, signal.SIGKILL)
        rig.wait()
        stdout, stderr = ctl.communicate(timeout=120)
    assert ctl.returncode == 3, stdout + stderr
    assert "rig lost" in stderr and "without a new valid frame for 2 ticks" in stderr
    frames = dump.frames()
    last_sample = max(ts for ts, f in frames if f.name == "DP_SENSOR")
    hb = [(ts, f) for ts, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    first_tick_after = min(int(f.values["HB_TICK"]) for ts, f in hb if ts > last_sample)
    final = hb[-1][1]
    assert final.values["HB_STATE"] == 3 and final.values["HB_FAULT"] == 3  # SAFE_STOP, rig lost
    assert int(final.values["HB_TICK"]) - first_tick_after == 2  # two ticks without samples
    after = [f for ts, f in frames if ts > last_sample and f.name == "SERVO_P_CMD"]
    assert after[-1].values["U_P_V"] == 0.0  # the swashplate goes to neutral
