"""Virtual rig and controller as two processes over python-can's UDP multicast, in a
private network namespace with loopback alone (nothing leaves the host)."""

import dataclasses
import re
import sys

import can
import numpy as np
import pytest

from drivers.bus import UDP_GROUP, private_netns_argv
from drivers.codec import FrameCodec
from drivers.profile import PROFILE_DIR, load_profile, shipped_profile
from rigctl.params import load_scenario
from rigctl.runtime.safety import Cause, SafetyState
from rigctl.sim import report, report_text, simulate

from .conftest import CONFIG_DIR, SCENARIOS
from .processes import merged_result, rig_and_controller_script, run
from .test_telemetry_mcap import RERUN

PLANT_STEP_S = shipped_profile().sensor_cycle_s  # the virtual rig's real-time step
FAST_PROFILE = PROFILE_DIR / "hst_e2e_1ms.toml"

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def in_netns(script: str, timeout_s: float):
    return run(private_netns_argv(["sh", "-c", script]), timeout_s)


def test_lockstep_over_udp_equals_simulation(tmp_path):
    path = SCENARIOS / "paper.toml"
    out = in_netns(rig_and_controller_script("udp_multicast", path, tmp_path, lockstep=True), 300)
    assert out.returncode == 0, (tmp_path / "ctl.log").read_text() + (
        tmp_path / "rig.log"
    ).read_text()
    result, _ = merged_result(path, tmp_path)
    assert report_text(result) == report_text(simulate(load_scenario(path)))


# A tick whose command goes out more than the margin's 20 ms of dead time later than a
# period after the tick before's (lateness + compute grew by that much), or an outage of
# the rig of more than 20 ms (its stall lines), is a stall of the machine, not of the loop: this VM's hypervisor holds a process,
# or both at once, for up to ~150 ms now and then, even a SCHED_FIFO loop pinned to a core
# (the time is counted as CPU of the thread it held: 59 ms of "compute" in one tick, 67 ms
# of the rig's "CPU" in the same 60 ms, at once; README "Figures"). Such a stall and the
# recovery after it (the amplifiers may have fallen back to neutral: 0.65 s to recover
# from saturation, README) are left out of the comparison; more than MAX_STALLS of them in
# 30 s is a failure.
STALL_S = 0.020
RECOVERY_S = 1.0
MAX_STALLS = 2
# The virtual rig stands in for the hardware, and on this VM its process can be held for
# ~100 ms too (seen: 94-146 ms, once in 10-20 runs with the other core busy; its log says
# so). Sensors silent that long are a lost rig by the spec (2 ticks), so the run ends in
# RIG_LOST, rightly. Such a run is judged on that: the stop is the rig's own outage (its
# stall lines: at least 9 plant steps in a row (no frame for > 100 ms) while the
# controller's last heartbeat it had heard was 3 or 4 ticks before the RIG_LOST tick K;
# rig_stall_before derives it for any stale window), and the ticks before it track within
# the same margin.
STALL_LINE = re.compile(r"the cycle stalled at (\S+) s: (\d+) plant steps fell due at once "
                        r"\(.*\); the controller's last heartbeat: tick (-?\d+)")  # fmt: skip
RIG_LOST_LINE = re.compile(r"rigctl: error: RIG_LOST at tick (\d+): \w+ \(0x[0-9A-F]+\) "
                           r"without a new valid frame for \d+ ticks")  # fmt: skip


def rig_outages(logs: str, step_s: float = PLANT_STEP_S) -> list[tuple[float, int, int]]:
    """The rig's stall lines as outages (start s, plant steps of ``step_s``, last heartbeat
    heard): a stall that begins at the step where the one before ended is the same outage
    (the rig went from one to the next without reading a frame, and what it sent between
    them was late)."""
    outages: list[tuple[float, int, int]] = []
    for m in STALL_LINE.finditer(logs):
        at_s, steps, heard = float(m.group(1)), int(m.group(2)), int(m.group(3))
        if outages and abs(outages[-1][0] + step_s * outages[-1][1] - at_s) < 0.05 * step_s:
            start_s, before, _ = outages.pop()
            at_s, steps = start_s, before + steps
        outages.append((at_s, steps, heard))
    return outages


def stall_windows(t_s: np.ndarray, timing_s: np.ndarray, logs: str, t_s_s: float,
                  step_s: float = PLANT_STEP_S) -> list[tuple[float, float]]:  # fmt: skip
    """The machine's stalls as windows of controller time judged apart: from a tick whose
    command went out more than STALL_S later than a period after the tick before's (its
    lateness plus compute grew by that much: the loop was held; a loop that runs behind
    its deadlines but steadily, as at 1 kHz on a slow machine, sends one command a tick),
    and from the controller's tick the rig had last heard before an outage of more than
    STALL_S (the outage began within 2 ticks of it), each for its length and RECOVERY_S;
    overlapping windows are one."""
    late = np.diff(timing_s[:, 0] + timing_s[:, 1], prepend=0.0) > STALL_S
    windows = [(t, t + RECOVERY_S) for t in t_s[late]]
    for _, steps, heard in rig_outages(logs, step_s):
        if steps * step_s > STALL_S and heard >= 0:
            start = heard * t_s_s
            windows.append((start, start + 2 * t_s_s + steps * step_s + RECOVERY_S))
    merged: list[tuple[float, float]] = []
    for lo, hi in sorted(windows):
        if merged and lo <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(hi, merged[-1][1]))
        else:
            merged.append((lo, hi))
    return merged


def rig_stall_before(logs: str, tick: int, stale_ticks: int = 2, t_s_s: float = 0.05,
                     step_s: float = PLANT_STEP_S) -> tuple[float, int, int] | None:  # fmt: skip
    """The rig's outage that explains RIG_LOST at ``tick`` K, if there is one.

    RIG_LOST at K is the first tick whose newest frame f is more than S = ``stale_ticks``
    ticks old, so t_(K-1) - f <= S T_s: f lies in [t_(K-S-1), t_(K-S)), and the outage
    began right after it, lasting over S T_s less one plant step. The rig had then heard
    the heartbeat of tick K-S-1 (sent at t_(K-S-1)), or K-S-2 if that one was still unread
    in its socket; never K-S's, sent after f. Where a tick is no longer than the rig's step
    (1 kHz), the rig reads heartbeats once a step, so one tick earlier is allowed too."""
    min_steps = round(stale_ticks * t_s_s / step_s) - 1
    earliest = tick - stale_ticks - (3 if t_s_s <= step_s else 2)
    for outage in rig_outages(logs, step_s):
        if outage[1] >= min_steps and earliest <= outage[2] <= tick - stale_ticks - 1:
            return outage
    return None


def run_realtime_and_judge(path, out_dir, *, bound_scenario=None, profile=None,
                           step_s=PLANT_STEP_S, margin=1.0) -> float:  # fmt: skip
    """Scenario ``path`` in real time over UDP, both sides on ``profile`` (whose sensor
    cycle is the rig's ``step_s``), judged: it completes, or the rig's own outage ended it
    (RIG_LOST by its stale window, rig_stall_before); the rig logged nearly every tick;
    at most MAX_STALLS machine stalls, the ticks after them judged apart (STALL_S); and
    the true torque's RMS error after 2 s within a margin of ``bound_scenario``'s (the same
    scenario by default) in-process simulation: 1.2 × its RMS (another noise draw) plus
    the reference's RMS slope × 20 ms (the 20 Hz loop's asynchronous sensor cycle and plant
    step: 20 ms of dead time), times ``margin``. Returns the RMS."""
    script = rig_and_controller_script("udp_multicast", path, out_dir, lockstep=False,
                                       profile=profile)  # fmt: skip
    out = in_netns(script, 300)
    logs = (out_dir / "ctl.log").read_text() + (out_dir / "rig.log").read_text()
    result, run_report = merged_result(path, out_dir)
    sc = result.scenario
    lost, rig_stall = RIG_LOST_LINE.search(logs), None
    if out.returncode == Cause.RIG_LOST and lost:
        rig_stall = rig_stall_before(logs, int(lost.group(1)), sc.safety.stale_ticks, sc.t_s_s,
                                     step_s)  # fmt: skip
    assert out.returncode == 0 or rig_stall, logs
    stats = run_report["scheduler"]
    ticks = int(lost.group(1)) - sc.safety.stale_ticks - 2 if rig_stall else sc.ticks
    assert stats["ticks"] == sc.ticks or rig_stall
    for key in (
        "lateness_p50_ms",
        "lateness_p99_ms",
        "lateness_max_ms",
        "deadline_misses",
        "rss_max_mib",
        "loop_wall_s",
        "cold_solves",
    ):
        assert key in stats
    t_s = result.column("t_s")
    settled = (t_s >= 2.0) & (np.arange(len(t_s)) < ticks)
    logged = ~np.isnan(result.column("tau_true_nm"))
    # the rig saw nearly every heartbeat (none to see when it stalled in the first 2 s)
    assert not settled.any() or logged[settled].mean() > 0.95
    stalls = stall_windows(t_s, np.load(out_dir / "ctl.npz")["timing_s"], logs, sc.t_s_s,
                           step_s)  # fmt: skip
    after_stall = np.zeros_like(settled)
    for lo, hi in stalls:
        after_stall |= (t_s >= lo) & (t_s < hi)
    judged = settled & logged & ~after_stall
    err = (result.column("tau_true_nm") - result.column("tau_ref_nm"))[judged]
    rt_rms = float(np.sqrt(np.mean(err**2))) if judged.any() else 0.0
    sim_rms = report(simulate(bound_scenario or sc))["torque_rms_error_nm"]
    t = np.arange(2.0, sc.duration_s, 0.01)
    slope_rms = np.sqrt(np.mean(np.gradient([sc.tau_m_ref_nm(x) for x in t], t) ** 2))
    print(f"real time over UDP: torque RMS {rt_rms:.3f} N·m (sim {sim_rms:.3f}) on "
          f"{int(judged.sum())} ticks, stalls judged apart {stalls} s, {stats}")  # fmt: skip
    if rig_stall:
        print(f"ended by the rig's own stall, RIG_LOST at tick {lost.group(1)}: {rig_stall}")
    assert len(stalls) <= MAX_STALLS, f"{len(stalls)} stalls of > {STALL_S * 1e3:g} ms: {stalls}"
    if judged.sum() == 0:
        return rt_rms  # the rig stalled within the first 2 s: its stop was judged above
    worst = np.argsort(-np.abs(err))[:5]
    assert rt_rms <= margin * (1.2 * sim_rms + slope_rms * 0.020), (
        f"largest errors {err[worst].round(2).tolist()} N·m at {t_s[judged][worst].tolist()} s\n"
        + logs
    )
    return rt_rms


def test_realtime_over_udp_tracks_within_margin_of_simulation(tmp_path):
    """30 s of the paper scenario at 20 Hz, judged against its own simulation."""
    run_realtime_and_judge(SCENARIOS / "paper_30s.toml", tmp_path)


def test_1_khz_in_real_time_over_udp_on_the_1_ms_profile(tmp_path):
    """5 s of paper_1khz (T_s 1 ms, a 10-tick stale window), both sides on the 1 ms
    profile: the rig steps and publishes every 1 ms (arming needs 5 frames in a row at
    most 1.5 ms apart), the loop computes 5000 ticks, and the torque tracks within twice
    the margin the 20 Hz loop is held to on the same 5 s (its simulation's). On this
    machine the loop's compute at 1 kHz is 0.5-1.0 ms a tick: when the machine slows, its
    ticks fall behind their deadlines, by more than 20 ms for the whole run in 8 of 20 runs
    with the other core busy (session 18), and the judge then counts stalls by the gaps
    between its commands, not by lateness (stall_windows). Not
    within the 1 kHz simulation's: with tick and sensor cycle equal, asynchronous real time
    lets a sample be read twice or a command miss the rig's step, as the two clocks' phase
    falls (RMS 0.030-0.117 N·m in 9 runs of 8 s at ff06a4b, 0.035-0.218 before the
    observer's noise was scaled to T_s; the 1 kHz simulation 0.02, the 20 Hz margin 0.22;
    README "1 kHz")."""
    path = tmp_path / "paper_1khz_5s.toml"
    path.write_text(f'[scenario]\nbase = "{SCENARIOS / "paper_1khz.toml"}"\nname = "paper_1khz_5s"\n'
                    f'duration_s = 5.0\nrig = "{CONFIG_DIR / "rig.toml"}"\n'
                    f'controller = "{CONFIG_DIR / "controller.toml"}"\n')  # fmt: skip
    twenty_hz = dataclasses.replace(load_scenario(SCENARIOS / "paper.toml"), duration_s=5.0)
    profile = load_profile(FAST_PROFILE)
    assert profile.sensor_cycle_s == load_scenario(path).t_s_s == 0.001
    run_realtime_and_judge(path, tmp_path, bound_scenario=twenty_hz, profile=FAST_PROFILE,
                           step_s=profile.sensor_cycle_s, margin=2.0)  # fmt: skip


# run 13 of a flake-check at 3ba80c9 (RIG_LOST at tick 35, the newest frame 146 ms old),
# and a third line made up
RUN_13 = """\
virtual-rig: the cycle stalled at 1.730 s: 8 plant steps fell due at once (in it 28.7 ms of CPU, 0 page faults, 0 involuntary switches); the controller's last heartbeat: tick 32
virtual-rig: the cycle stalled at 1.810 s: 6 plant steps fell due at once (in it 62.3 ms of CPU, 0 page faults, 0 involuntary switches); the controller's last heartbeat: tick 32
virtual-rig: the cycle stalled at 5.000 s: 12 plant steps fell due at once (in it 0.6 ms of CPU, 0 page faults, 0 involuntary switches); the controller's last heartbeat: tick 96
"""


def test_the_stalls_judged_apart_and_the_outage_behind_a_rig_lost_are_read_from_the_logs():
    assert rig_outages(RUN_13) == [(1.73, 14, 32), (5.0, 12, 96)]  # 8 + 6 steps in a row
    assert rig_stall_before(RUN_13, 35) == (1.73, 14, 32)
    assert rig_stall_before(RUN_13, 36) == (1.73, 14, 32)  # K-4 heard: K-3's still unread
    for tick in (34, 37, 60):  # heard K-2 (sent after the last frame), or K-5 and before
        assert rig_stall_before(RUN_13, tick) is None
    # the rig's outages from the controller's tick it last heard (32, 96), and a tick whose
    # command went out 75 ms late (run 14 at 9f017ff: 59 ms of compute at 9.1 s)
    t_s = np.arange(600) * 0.05
    timing = np.zeros((600, 2))
    timing[182] = (0.0154, 0.0593)
    expected = [(1.6, 1.6 + 0.1 + 0.14 + RECOVERY_S), (4.8, 4.8 + 0.1 + 0.12 + RECOVERY_S),
                (9.1, 9.1 + RECOVERY_S)]  # fmt: skip
    np.testing.assert_allclose(stall_windows(t_s, timing, RUN_13, 0.05), expected)
    timing[20] = (0.005, 0.010)  # 15 ms: within the margin's dead time
    timing[190] = (0.030, 0.001)  # within the first one's recovery: the same stall
    np.testing.assert_allclose(stall_windows(t_s, timing, "", 0.05), [(9.1, 9.5 + RECOVERY_S)])
    assert rig_stall_before(RUN_13, 100) == (5.0, 12, 96)
    short = RUN_13.splitlines()[0] + "\n"  # 8 steps alone: 80 ms, not a lost rig
    assert rig_stall_before(short, 35) is None


def test_killed_rig_is_noticed_within_two_ticks_over_udp(tmp_path):
    """Two processes and an independent observer (python-can's own Logger on the group):
    SIGKILL of the virtual rig; the controller stops after two ticks without samples,
    with the safe values on the bus, and exits non-zero with a clear line.

    The ticks are counted from the rig's last sample before the SAFE_STOP heartbeat: on
    this machine a process can stall for 100 ms (a first touch of memory waits up to
    42 ms on the hypervisor), and a rig silenced that way before the kill is the same
    case for the controller."""
    py, scenario = sys.executable, SCENARIOS / "paper_30s.toml"
    observer = (f"import can, time; bus = can.Bus(interface='udp_multicast', channel='{UDP_GROUP}', "
                f"hop_limit=0); n = can.Notifier(bus, [can.Logger('{tmp_path}/bus.log')]); "
                "time.sleep(25); n.stop(); bus.shutdown()")  # fmt: skip
    script = (
        f'{py} -c "{observer}" & obs=$!; sleep 1; '
        f"{py} -m virtual_rig.cli --bus udp_multicast --scenario {scenario} > {tmp_path}/rig.log 2>&1 & rig=$!; "
        f"{py} -m rigctl.cli run --bus udp_multicast --scenario {scenario} > {tmp_path}/ctl.log 2>&1 & ctl=$!; "
        f"sleep 8; kill -KILL $rig; wait $ctl; code=$?; wait $obs; exit $code"
    )
    out = in_netns(script, 120)
    logs = "\n".join((tmp_path / f"{name}.log").read_text() for name in ("ctl", "rig"))
    assert out.returncode == Cause.RIG_LOST, logs
    assert "rigctl: error: RIG_LOST at tick" in logs
    assert "without a new valid frame for 2 ticks" in logs
    codec = FrameCodec()
    frames = [(m.timestamp, codec.decode(m)) for m in can.LogReader(str(tmp_path / "bus.log"))
              if m.arbitration_id in codec.owner_ids | {codec.frame_id("DP_SENSOR")}]  # fmt: skip
    hb = [(ts, f) for ts, f in frames if f.name == "RIGCTL_HEARTBEAT"]
    stop_ts = next(ts for ts, f in hb if f.values["HB_STATE"] == SafetyState.SAFE_STOP)
    last_sample = max(ts for ts, f in frames if f.name == "DP_SENSOR" and ts < stop_ts)
    silent = [f for ts, f in hb if last_sample < ts <= stop_ts]
    print(f"the rig's last sample {stop_ts - last_sample:.3f} s before the SAFE_STOP heartbeat")
    assert int(silent[-1].values["HB_TICK"]) - int(silent[0].values["HB_TICK"]) == 2, logs
    u_p = [f for ts, f in frames if f.name == "SERVO_P_CMD"]
    assert u_p[-1].values["U_P_V"] == 0.0


def test_demo_runs_rig_and_controller_and_records_the_live_view(tmp_path):
    """`rigctl demo` as the README's main command runs it (lockstep here, for time): the rig
    and the controller on the default bus, the Rerun traces of both written where it says."""
    rrd = tmp_path / "demo.rrd"
    out = run([sys.executable, "-m", "rigctl.cli", "demo", "--lockstep", "--scenario",
               str(SCENARIOS / "paper_30s.toml"), "--rerun", f"save:{rrd}"], 300)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "scenario complete after 600 ticks" in out.stdout
    assert "true torque RMS error" in out.stderr  # the rig's own summary
    verify = run([str(RERUN), "rrd", "verify", str(rrd), str(rrd.with_name("demo.rig.rrd"))], 120)
    assert verify.returncode == 0, verify.stderr
