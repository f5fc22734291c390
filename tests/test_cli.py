"""`rigctl` and `virtual-rig` as a user runs them; a refusal is exit 2 with a line per
problem, before anything starts."""

import json
import os
import subprocess
import sys

import pytest

from drivers.codec import FrameCodec

from . import cli_probe
from .conftest import SCENARIOS

REPORT_KEYS = {
    "torque_rms_error_nm",
    "torque_max_error_nm",
    "torque_range_nm",
    "alpha_m_rms_error",
    "alpha_p_rms_estimation_error",
    "q_u_rms_estimation_error_m3_per_s",
    "tau_u_rms_estimation_error_nm",
    "max_closed_loop_spectral_radius",
    "ticks",
    "wall_time_s",
    "realtime_factor",
}


def rigctl(*args):
    return subprocess.run(
        [sys.executable, "-m", "rigctl.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_sim_writes_report_and_figures(tmp_path):
    out = rigctl("sim", str(SCENARIOS / "paper.toml"), "--report", str(tmp_path / "r.json"),
                 "--plot", str(tmp_path / "plots"))  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "paper: 1600 ticks" in out.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep.keys() >= REPORT_KEYS
    assert rep["ticks"] == 1600
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    for fig in ("fig07", "fig08", "fig09", "fig10", "fig11", "fig12", "fig13"):
        assert any(name.startswith(fig) for name in pngs), pngs
    assert all((tmp_path / "plots" / n).stat().st_size > 10_000 for n in pngs)


def test_bad_scenario_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nname = "x"\nduration_s = 10\nt_s_s = 0.05\nseed = 1\nspeed = 3\n')
    out = rigctl("sim", str(bad))
    assert out.returncode == 2
    assert f"{bad}:scenario.speed: unknown key" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    "bus", [("virtual:refused", "--require-certificate"), ("pcan:PCAN_USBBUS1,bitrate=500000",)]
)
def test_run_refuses_an_uncertified_configuration(tmp_configs, bus):
    """dev_u_fb_v = 10: every frozen loop is stable, yet switching between two operating
    points grows the state (rigctl verify says not certified). Nothing may reach the bus:
    on a software bus when asked to check, on any CAN adapter always."""
    ctl = tmp_configs / "controller.toml"
    ctl.write_text(ctl.read_text().replace("dev_u_fb_v = 1.0", "dev_u_fb_v = 10.0"))
    out = rigctl("run", "--scenario", str(tmp_configs / "scenarios" / "paper_30s.toml"),
                 "--bus", *bus)  # fmt: skip
    assert out.returncode == 2
    assert "refusing to arm: the configuration is not certified" in out.stderr
    assert "paper_30s on" not in out.stdout and "cannot open" not in out.stderr  # no bus


def test_an_adapter_that_cannot_open_is_one_line_and_exit_2(tmp_configs):
    """Any python-can interface by its spec; here no PCAN library or device."""
    out = rigctl("run", "--scenario", str(tmp_configs / "scenarios" / "paper_30s.toml"),
                 "--bus", "pcan:PCAN_USBBUS1,bitrate=500000", "--allow-uncertified")  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert "rigctl: bus pcan:PCAN_USBBUS1,bitrate=500000: cannot open: " in out.stderr
    assert "Traceback" not in out.stderr


def test_run_rejects_a_dbc_without_a_required_signal(tmp_path):
    dbc = tmp_path / "broken.dbc"
    text = (SCENARIOS.parent.parent / "drivers" / "hst_rig.dbc").read_text()
    dbc.write_text(text.replace(' SG_ U_M_V : 16|16@1- (0.001,0) [-10|10] "V" SERVO_M\n', ""))
    out = rigctl("run", "--scenario", str(SCENARIOS / "paper_30s.toml"), "--bus", "virtual:x",
                 "--dbc", str(dbc))  # fmt: skip
    assert out.returncode == 2
    assert f"{dbc}:SERVO_M_CMD.U_M_V: required signal missing" in out.stderr
    assert "paper_30s on" not in out.stdout


# ------------------------------------------- every path and option checked before anything


def short(tmp_configs, duration_s=0.5, extra=""):
    """A scenario of the paper's references, ``duration_s`` long, in a copy of configs/."""
    path = tmp_configs / "scenarios" / "short.toml"
    path.write_text(
        f'[scenario]\nbase = "paper.toml"\nname = "short"\nduration_s = {duration_s}\n{extra}'
    )
    return path


def refused(watched, *needles):
    """Exit 2, every stderr line naming a file:key or an option, nothing started."""
    assert watched.code == 2, (watched.code, watched.stderr)
    assert watched.started_nothing, watched
    text = watched.stderr
    for needle in needles:
        assert needle in text, text
    assert "Traceback" not in text
    return watched


def test_trace_to_an_unwritable_path_is_refused_before_the_run(tmp_configs):
    path = short(tmp_configs)
    for trace, why in [("/sys/ctl.npz", "cannot write: Permission denied"),
                       (f"{path}/ctl.npz", f"the directory {path} does not exist (it is not created)"),
                       (f"{tmp_configs}/ctl.txt", "expected a .npz file")]:  # fmt: skip
        w = refused(cli_probe.rigctl(["run", "--scenario", str(path), "--bus", "virtual:x",
                                      "--lockstep", "--trace", trace]), f"--trace {trace}: {why}")  # fmt: skip
        assert w.stdout == ""  # no run started


def test_record_into_a_nonexistent_directory_is_refused_and_creates_none(tmp_path, tmp_configs):
    target = tmp_path / "nonexistent" / "deeper" / "x.mcap"
    for argv in (["sim", str(short(tmp_configs))],
                 ["run", "--scenario", str(short(tmp_configs)), "--bus", "virtual:x"]):  # fmt: skip
        refused(cli_probe.rigctl([*argv, "--record", str(target)]),
                f"--record {target}: the directory {target.parent} does not exist")  # fmt: skip
    assert not (tmp_path / "nonexistent").exists()


@pytest.mark.parametrize("mode", ["bogus", "save:", "serve:0", "spawn:99999"])
def test_rerun_bogus_is_refused_before_the_bus_opens_and_before_real_time_setup(tmp_configs, mode):
    """Was refused after the bus was open and SCHED_FIFO/mlockall applied."""
    w = refused(cli_probe.rigctl(["run", "--scenario", str(short(tmp_configs)), "--bus",
                                  "virtual:x", "--rerun", mode]), f"--rerun '{mode}': ")  # fmt: skip
    assert w.realtime_setups == 0 and w.buses_opened == []


def test_demo_checks_the_scenario_before_starting_the_namespace_or_the_rig(tmp_configs):
    path = short(tmp_configs, duration_s="nan")
    for bus in ("virtual:x", "udp_multicast"):  # udp_multicast: the private namespace path
        w = refused(cli_probe.rigctl(["demo", "--scenario", str(path), "--bus", bus]),
                    f"{path}:scenario.duration_s: expected a number in [0.05, 86400] s")  # fmt: skip
        assert w.processes == []


def test_demo_checks_its_outputs_before_starting_anything(tmp_path, tmp_configs):
    target = tmp_path / "none" / "x.mcap"
    refused(cli_probe.rigctl(["demo", "--scenario", str(short(tmp_configs)), "--bus", "virtual:x",
                              "--record", str(target)]), f"--record {target}: the directory")  # fmt: skip


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e9", "soon"])
def test_rig_timeout_nan_is_refused_with_its_range(tmp_configs, value):
    """--rig-timeout nan was an endless busy loop at SCHED_FIFO 50 that ignored SIGTERM."""
    refused(cli_probe.rigctl(["run", "--scenario", str(short(tmp_configs)), "--bus", "virtual:x",
                              "--rig-timeout", value]),
            f"argument --rig-timeout: '{value}': expected seconds in (0, 3600]")  # fmt: skip


def test_cpu_that_is_not_available_is_refused(tmp_configs):
    refused(cli_probe.rigctl(["run", "--scenario", str(short(tmp_configs)), "--bus", "virtual:x",
                              "--cpu", "4096"]), "argument --cpu: '4096': expected one of the CPUs")  # fmt: skip


def test_report_and_plot_paths_are_checked_before_the_simulation(tmp_path, tmp_configs):
    path = short(tmp_configs)
    report, plot = tmp_path / "no" / "r.json", tmp_path / "no" / "plots"
    w = refused(cli_probe.rigctl(["sim", str(path), "--report", str(report), "--plot", str(plot)]),
                f"--report {report}: the directory {report.parent} does not exist",
                f"--plot {plot}: the directory {plot.parent} does not exist")  # fmt: skip
    assert w.stdout == "" and not report.parent.exists()
    (tmp_path / "file").write_text("")
    refused(cli_probe.rigctl(["sim", str(path), "--plot", str(tmp_path / "file")]),
            f"--plot {tmp_path / 'file'}: not a directory")  # fmt: skip
    refused(cli_probe.rigctl(["run", "--scenario", str(path), "--bus", "virtual:x", "--report",
                              str(tmp_path)]), f"--report {tmp_path}: a directory, expected a file")  # fmt: skip


def test_all_option_and_file_problems_are_reported_together(tmp_path, tmp_configs):
    path = short(tmp_configs, extra="seed = -3\n")
    w = refused(cli_probe.rigctl(["run", "--scenario", str(path), "--bus", "bogus:x", "--trace",
                                  "/sys/t.npz", "--rerun", "nope"]))  # fmt: skip
    assert len(w.problems()) == 4, w.stderr
    assert all(line.startswith("rigctl: ") for line in w.problems())


def test_sim_and_run_accept_good_outputs_and_write_them(tmp_path, tmp_configs):
    """The probe leaves nothing behind where it checks: only the run writes its outputs."""
    path = short(tmp_configs)
    w = cli_probe.rigctl(["sim", str(path), "--report", str(tmp_path / "r.json")])
    assert w.code == 0, w.stderr
    assert json.loads((tmp_path / "r.json").read_text())["ticks"] == 10
    refused(cli_probe.rigctl(["sim", str(path), "--report", str(tmp_path / "none" / "r.json")]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["configs", "r.json"]


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ("babble:DP_SENSOR@1+1=1e9", "param: babble takes a number in [0.1, 10] frames/ms, got 1000000000.0"),
        ("delay:DP_SENSOR@1+1=-500", "param: delay takes a number in (0, 10000] ms, got -500.0"),
        ("drop:DP_SENSOR@nan+1", "start_s: expected a number of seconds in [0, ∞), got nan"),
        ("drop:DP_SENSOR@5+1", "start_s: 5 s is not before the run's end at 0.5 s: the fault would never act"),
        ("bus_loss@0.1+1", "fault bus_loss needs a SocketCAN interface, not virtual:"),
    ],
)  # fmt: skip
def test_virtual_rig_refuses_a_bad_fault_before_the_bus_opens(tmp_configs, fault, message):
    """babble=1e9 flooded ~1 M frames and ignored SIGTERM; delay=-500 was accepted;
    start nan silently never fired."""
    refused(cli_probe.virtual_rig(["--scenario", str(short(tmp_configs)), "--bus", "virtual:x",
                                   "--fault", fault]), message)  # fmt: skip


def test_virtual_rig_refuses_bad_options_before_the_bus_opens(tmp_configs):
    path = short(tmp_configs)
    refused(cli_probe.virtual_rig(["--scenario", str(path), "--duration", "nan"]),
            "argument --duration: 'nan': expected seconds in (0, 86400]")  # fmt: skip
    refused(cli_probe.virtual_rig(["--scenario", str(path), "--bus", "virtual:x", "--trace",
                                   "/sys/rig.npz"]), "--trace /sys/rig.npz: cannot write")  # fmt: skip
    refused(cli_probe.virtual_rig(["--scenario", str(path), "--bus", "virtual:x", "--rerun",
                                   f"save:{path.parent}/none/x.rrd"]),
            f"--rerun save:{path.parent}/none/x.rrd {path.parent}/none/x.rig.rrd: the directory")  # fmt: skip


def test_virtual_rig_with_a_good_fault_runs_and_its_frames_reach_the_bus(tmp_configs):
    w = cli_probe.virtual_rig(["--scenario", str(short(tmp_configs)), "--bus", "virtual:probe",
                               "--duration", "0.1", "--fault", "babble:DP_SENSOR@0+1=10"],
                              channel="probe")  # fmt: skip
    assert w.code == 0, w.stderr
    babble = [m for m in w.frames if m.arbitration_id == 0x100 and bytes(m.data) == bytes(8)]
    assert 0 < len(babble) <= 100 * 11  # at most 100 a 10 ms step


def test_sim_whose_riccati_solve_fails_exits_5_not_with_a_traceback(tmp_configs):
    """dare_max_iter = 1 is in range, but one doubling step never converges: the
    simulation's numerical failure is exit 5 (NUMERICAL), as in rigctl run."""
    ctl = tmp_configs / "controller.toml"
    ctl.write_text(ctl.read_text().replace("dare_max_iter = 60", "dare_max_iter = 1"))
    w = cli_probe.rigctl(["sim", str(short(tmp_configs))])
    assert w.code == 5
    assert w.stderr == "rigctl: numerical failure: no stabilising solution after 1 doubling steps\n"


LOAD_TIME_CASES = {
    # the "inputs accepted that should be refused at load time", as rigctl run sees them
    "duration_nan": ("scenario", "duration_s = 0.5", "duration_s = nan", "scenario.duration_s"),
    "duration_inf": ("scenario", "duration_s = 0.5", "duration_s = inf", "scenario.duration_s"),
    "duration_true": ("scenario", "duration_s = 0.5", "duration_s = true", "scenario.duration_s"),
    "duration_shorter_than_a_tick": ("scenario", "duration_s = 0.5", "duration_s = 0.01", "scenario.duration_s"),
    "t_s_s_true": ("scenario", "duration_s = 0.5", "duration_s = 0.5\nt_s_s = true", "scenario.t_s_s"),
    "t_s_not_a_list": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.alpha_m]\nt_s = 3\nvalue = [0.9]", "reference.alpha_m.t_s"),
    "rig_5": ("scenario", "duration_s = 0.5", "duration_s = 0.5\nrig = 5", "scenario.rig"),
    "fault_5": ("scenario", "[scenario]", "fault = 5\n[scenario]", "fault"),
    "tau_500": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.tau_m_nm]\nt_s = [0.0]\nvalue = [500.0]", "reference.tau_m_nm"),
    "alpha_m_5": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.alpha_m]\nt_s = [0.0]\nvalue = [5.0]", "reference.alpha_m.value[0]"),
    "alpha_m_0": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.alpha_m]\nt_s = [0.0]\nvalue = [0.0]", "reference.alpha_m.value[0]"),
    "omega_p_0": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.omega_p_rad_per_s]\nt_s = [0.0]\nvalue = [0.0]", "reference.omega_p_rad_per_s.value[0]"),
    "omega_p_1e4": ("scenario", "duration_s = 0.5", "duration_s = 0.5\n[reference.omega_p_rad_per_s]\nt_s = [0.0]\nvalue = [1e4]", "reference.omega_p_rad_per_s.value[0]"),
    "u_p_limit_99": ("rig", "u_p_limit_v = 10.0", "u_p_limit_v = 99", "pump.u_p_limit_v"),
    "j_v_900": ("rig", "j_v_kg_m2 = 1.5", "j_v_kg_m2 = 900", "mechanics.j_v_kg_m2"),
    "stale_ticks_100": ("controller", "stale_ticks = 2", "stale_ticks = 100", "safety.stale_ticks"),
    "safe_ramp_0_001": ("controller", "safe_ramp_u_p_v_per_s = 0.0", "safe_ramp_u_p_v_per_s = 0.001", "safety.safe_ramp_u_p_v_per_s"),
    "missing_key": ("controller", "dare_tol = 1e-10\n", "", "riccati.dare_tol"),
    "fault_param_abc": ("scenario", "duration_s = 0.5", 'duration_s = 0.5\n[[fault]]\nname = "delay"\ntarget = "DP_SENSOR"\nstart_s = 0.1\nduration_s = 1\nparam = "abc"', "fault[0].param"),
    "fault_start_nan": ("scenario", "duration_s = 0.5", 'duration_s = 0.5\n[[fault]]\nname = "drop"\ntarget = "DP_SENSOR"\nstart_s = nan\nduration_s = 1', "fault[0].start_s"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(LOAD_TIME_CASES))
def test_load_time_case_is_refused_by_run_with_nothing_on_the_bus(tmp_configs, case):
    """Each case: exit 2, one line naming file:table.key and what is allowed, no bus
    opened, no frame on the channel, no real-time setup."""
    which, old, new, key = LOAD_TIME_CASES[case]
    scenario = short(tmp_configs)
    path = {"scenario": scenario, "rig": scenario.parent / "../rig.toml",
            "controller": scenario.parent / "../controller.toml"}[which]  # fmt: skip
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    channel = cli_probe.new_channel()
    w = refused(cli_probe.rigctl(["run", "--scenario", str(scenario), "--bus", f"virtual:{channel}",
                                  "--lockstep"], channel))  # fmt: skip
    (line,) = w.problems()
    assert line.startswith(f"rigctl: {path}:{key}: "), line


def test_output_that_is_a_fifo_is_refused_without_waiting_for_a_reader(tmp_path, tmp_configs):
    fifo = tmp_path / "trace.npz"
    os.mkfifo(fifo)
    refused(cli_probe.rigctl(["run", "--scenario", str(short(tmp_configs)), "--bus", "virtual:x",
                              "--trace", str(fifo)]), f"--trace {fifo}: cannot write: ")  # fmt: skip


def test_sim_shorter_than_the_settle_time_and_at_constant_torque_reports(tmp_path, tmp_configs):
    """A run shorter than the 2 s settle time has no settled samples, a constant torque
    reference no range: the report is written all the same, no traceback."""
    path = short(tmp_configs, extra="[reference.tau_m_nm]\nt_s = [0.0]\nvalue = [20.0]\n")
    w = cli_probe.rigctl(["sim", str(path), "--report", str(tmp_path / "r.json")])
    assert w.code == 0, w.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["torque_range_nm"] == 0.0 and rep["ticks"] == 10


def test_run_whose_warm_up_cannot_solve_exits_5_with_the_safe_values(tmp_configs):
    """The same failure on the bus: the warm-up step raises, the run ends as NUMERICAL
    (exit 5) in one line, and the bus holds the SAFE_STOP heartbeat and the safe values."""
    ctl = tmp_configs / "controller.toml"
    ctl.write_text(ctl.read_text().replace("dare_max_iter = 60", "dare_max_iter = 1"))
    w = cli_probe.rigctl(["run", "--scenario", str(short(tmp_configs)), "--bus", "virtual:warm"],
                         channel="warm")  # fmt: skip
    assert w.code == 5, w.stderr
    assert "rigctl: error: no start: warm-up step failed: no stabilising solution" in w.stderr
    assert "Traceback" not in w.stderr
    db = FrameCodec().db
    sent = {db.get_message_by_frame_id(m.arbitration_id).name:
            db.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in w.frames}  # fmt: skip
    assert (sent["RIGCTL_HEARTBEAT"]["HB_STATE"], sent["RIGCTL_HEARTBEAT"]["HB_FAULT"]) == (3, 5)
    assert sent["SERVO_P_CMD"]["U_P_V"] == 0.0
