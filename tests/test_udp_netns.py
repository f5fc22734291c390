"""Virtual rig and controller as two processes over python-can's UDP multicast, in a
private network namespace with loopback alone (nothing leaves the host)."""

import json

import numpy as np
import pytest

from drivers.bus import private_netns_argv
from rigctl.params import load_scenario
from rigctl.sim import TIMING_KEYS, report, simulate

from .conftest import SCENARIOS
from .processes import merged_result, rig_and_controller_script, run

pytestmark = pytest.mark.slow


def in_netns(script: str, timeout_s: float):
    return run(private_netns_argv(["sh", "-c", script]), timeout_s)


def test_lockstep_over_udp_equals_simulation(tmp_path):
    path = SCENARIOS / "paper.toml"
    out = in_netns(rig_and_controller_script("udp_multicast", path, tmp_path, lockstep=True), 300)
    assert out.returncode == 0, (tmp_path / "ctl.log").read_text() + (
        tmp_path / "rig.log"
    ).read_text()
    result, _ = merged_result(path, tmp_path)

    def text(r):
        return json.dumps({k: v for k, v in report(r).items() if k not in TIMING_KEYS})

    assert text(result) == text(simulate(load_scenario(path)))


def test_realtime_over_udp_tracks_within_margin_of_simulation(tmp_path):
    """30 s of the paper scenario at 20 Hz. Margin against the in-process simulation: the
    asynchronous 10 ms sensor cycle and plant step add up to 20 ms of dead time, which on
    the reference's RMS slope is the extra torque error allowed, plus 20 % for another
    noise realisation."""
    path = SCENARIOS / "paper_30s.toml"
    out = in_netns(rig_and_controller_script("udp_multicast", path, tmp_path, lockstep=False), 300)
    logs = (tmp_path / "ctl.log").read_text() + (tmp_path / "rig.log").read_text()
    assert out.returncode == 0, logs
    result, run_report = merged_result(path, tmp_path)
    sc = result.scenario
    stats = run_report["scheduler"]
    assert stats["ticks"] == sc.ticks == 600
    for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "deadline_misses"):
        assert key in stats
    settled = result.column("t_s") >= 2.0
    logged = ~np.isnan(result.column("tau_true_nm"))
    assert logged[settled].mean() > 0.95  # the rig saw nearly every heartbeat
    err = (result.column("tau_true_nm") - result.column("tau_ref_nm"))[settled & logged]
    rt_rms = float(np.sqrt(np.mean(err**2)))
    sim_rms = report(simulate(sc))["torque_rms_error_nm"]
    t = np.arange(2.0, sc.duration_s, 0.01)
    slope_rms = np.sqrt(np.mean(np.gradient([sc.tau_m_ref_nm(x) for x in t], t) ** 2))
    print(f"real time over UDP: torque RMS {rt_rms:.3f} N·m (sim {sim_rms:.3f}), {stats}")
    assert rt_rms <= 1.2 * sim_rms + slope_rms * 0.020
