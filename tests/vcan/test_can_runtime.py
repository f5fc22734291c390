"""The runtime on a real SocketCAN vcan0 (run through scripts/vcan-run), observed by
can-utils' candump -L: lockstep equals `rigctl sim`, and the bus holds what the runtime said.

Real time stays on the host (tests/test_udp_netns.py): Python runs ~20x slower in the
QEMU guest, where a tick costs 22 ms at the median and 60 ms at p99 on one vCPU (58 ms
median on two), and the rig and the controller cannot both hold their cycles there."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import can
import pytest

from drivers.codec import FrameCodec, FrameError
from rigctl.params import load_scenario
from rigctl.sim import report_text, simulate

from ..processes import ROOT, merged_result, rig_and_controller_script, run

pytestmark = pytest.mark.vcan
BUS = "socketcan:vcan0"
# 200 ticks, every frame of each compared all the same: the whole of paper_30s (600 ticks)
# took 69 s in the guest (session 14), the vcan suite's longest test
LOCKSTEP_RUN_S = 10.0


def paper_cut_to(configs: Path, duration_s: float) -> Path:
    """configs/scenarios/paper_30s.toml ending after ``duration_s``, written into
    ``configs``, a copy of configs/ (tmp_configs), where its rig and controller files are."""
    path = configs / "scenarios" / f"paper_{duration_s:g}s.toml"
    path.write_text(f'[scenario]\nbase = "paper_30s.toml"\nduration_s = {duration_s}\n')
    return path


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
        """(timestamp, checked frame) of every valid frame candump logged, via python-can;
        the frames that fail the checks (injected faults) are counted in ``self.invalid``."""
        codec, valid, self.invalid = FrameCodec(), [], 0
        for m in can.LogReader(str(self.path)):
            try:
                valid.append((m.timestamp, codec.decode(m)))
            except FrameError:
                self.invalid += 1
        return valid


def test_lockstep_over_vcan_equals_simulation_and_candump_agrees(tmp_path, tmp_configs):
    """Lockstep on vcan0: the report equals `rigctl sim`'s number for number, and candump's
    log holds exactly the frames, per tick, and the values the runtime reported."""
    scenario = paper_cut_to(tmp_configs, LOCKSTEP_RUN_S)
    with Candump(tmp_path / "bus.log") as dump:
        out = run(
            ["sh", "-c", rig_and_controller_script(BUS, scenario, tmp_path, lockstep=True)], 900
        )
    assert out.returncode == 0, (tmp_path / "ctl.log").read_text() + (
        tmp_path / "rig.log"
    ).read_text()
    result, run_report = merged_result(scenario, tmp_path)
    assert result.trace.shape[0] == LOCKSTEP_RUN_S / 0.05
    assert report_text(result) == report_text(simulate(load_scenario(scenario)))
    stats = run_report["scheduler"]
    results = Path(os.environ.get("VCAN_RESULTS", ROOT / ".vcan-out"))
    results.mkdir(parents=True, exist_ok=True)
    (results / "guest_lockstep_scheduler.json").write_text(json.dumps(stats))
    print(f"guest tick cost (lockstep on vcan0): {stats}")

    by_name = {}
    for ts, f in dump.frames():
        by_name.setdefault(f.name, []).append((ts, f))
    ticks = result.trace.shape[0]
    # one command pair, one heartbeat and one sync per tick; one sample of each sensor per
    # tick (tick 0's asked for until it came)
    for name in ("SERVO_P_CMD", "SERVO_M_CMD", "RIGCTL_HEARTBEAT"):
        assert len(by_name[name]) == ticks + 1, name  # + the safe values at the end
    assert [int(f.values["SYNC_TICK"]) for _, f in by_name["LOCKSTEP_SYNC"]][-ticks:] == list(
        range(ticks)
    )
    assert [int(f.values["HB_TICK"]) for _, f in by_name["RIGCTL_HEARTBEAT"]][:ticks] == list(
        range(ticks)
    )
    for name in ("DP_SENSOR", "OMEGA_M_SENSOR", "PUMP_DRIVE_SPEED"):
        assert len(by_name[name]) >= ticks, name
    # the commands on the bus are the ones the runtime logged, tick by tick
    assert [f.values["U_P_V"] for _, f in by_name["SERVO_P_CMD"]][:ticks] == list(
        result.column("u_p_v")
    )
    assert [f.values["U_M_V"] for _, f in by_name["SERVO_M_CMD"]][:ticks] == list(
        result.column("u_m_v")
    )
    # and the samples the runtime used are the last ones on the bus before each of its ticks
    dp_bus = [f.values["DP_PA"] for _, f in by_name["DP_SENSOR"]][-(ticks - 1) :]
    assert dp_bus == list(result.column("dp_meas_pa"))[1:]
    # the final heartbeat: SAFE_STOP after the scenario, the pump valve commanded to 0 V
    assert by_name["RIGCTL_HEARTBEAT"][-1][1].values["HB_STATE"] == 3
    assert by_name["SERVO_P_CMD"][-1][1].values["U_P_V"] == 0.0
