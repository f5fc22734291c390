"""`rigctl sim` as a user runs it."""

import json
import subprocess
import sys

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


def test_run_refuses_an_uncertified_configuration(tmp_configs):
    """dev_u_fb_v = 10: every frozen loop is stable, yet switching between two operating
    points grows the state (rigctl verify says not certified). Nothing may reach the bus."""
    ctl = tmp_configs / "controller.toml"
    ctl.write_text(ctl.read_text().replace("dev_u_fb_v = 1.0", "dev_u_fb_v = 10.0"))
    out = rigctl("run", "--scenario", str(tmp_configs / "scenarios" / "paper_30s.toml"),
                 "--bus", "virtual:refused", "--require-certificate")  # fmt: skip
    assert out.returncode == 2
    assert "refusing to arm: the configuration is not certified" in out.stderr
    assert "paper_30s on" not in out.stdout  # the bus was never opened


def test_run_rejects_a_dbc_without_a_required_signal(tmp_path):
    dbc = tmp_path / "broken.dbc"
    text = (SCENARIOS.parent.parent / "drivers" / "hst_rig.dbc").read_text()
    dbc.write_text(text.replace(' SG_ U_M_V : 16|16@1- (0.001,0) [-10|10] "V" SERVO_M\n', ""))
    out = rigctl("run", "--scenario", str(SCENARIOS / "paper_30s.toml"), "--bus", "virtual:x",
                 "--dbc", str(dbc))  # fmt: skip
    assert out.returncode == 2
    assert f"{dbc}:SERVO_M_CMD.U_M_V: required signal missing" in out.stderr
    assert "paper_30s on" not in out.stdout
