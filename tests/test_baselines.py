"""The baselines of rigctl.control.registry: each stabilises the nominal plant on the paper
scenario, runs over the bus as in simulation, and is tuned and designed as documented."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from rigctl.compare import METRIC_KEYS, run_metrics
from rigctl.control.controller import ControlOutput
from rigctl.control.gain_scheduled_pi import (
    GainScheduledPi,
    PiTuning,
    gain_schedule,
    linearised_plant,
    zoh,
)
from rigctl.control.lqr_pi import lqr_gain, nominal_point
from rigctl.control.registry import CONTROLLERS, make_controller
from rigctl.control.sdre_pi import design_model
from rigctl.sim import CONTROL_COLUMNS, simulate

from .virtual_bus import run_over_virtual_bus

# the torque RMS error after 2 s each may reach on the paper scenario (N·m): measured
# 0.083, 1.38, 1.23, 3.26; the bounds leave room for BLAS differences, not for a regression
# of the full structure
PAPER_RMS_BOUND_NM = {"full": 0.1, "sdre_pi": 1.8, "lqr_pi": 1.6, "gs_pi": 4.0}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_each_controller_stabilises_the_nominal_plant_on_the_paper_scenario(paper, name):
    result = simulate(dataclasses.replace(paper, controller_name=name))
    m = run_metrics(result)
    assert np.isfinite(result.trace).all()
    # no oscillation left at the end, and tracking within the measured figure
    assert m["torque_error_highpass_rms_tail_nm"] < 0.1, m
    assert m["torque_rms_error_nm"] < PAPER_RMS_BOUND_NM[name], m
    assert m["ticks_u_p_saturated"] == 0
    assert set(METRIC_KEYS) <= m.keys()


def test_every_controller_gives_the_outputs_the_loop_and_telemetry_take(paper):
    shapes = {"x_hat": (6,), "k_w": (3,), "h": (6, 2), "a_closed_loop": (3, 3),
              "a_observer_error": (6, 6)}  # fmt: skip
    for name in CONTROLLERS:
        ctl = make_controller(name, paper.model, paper.controller, paper.t_s_s, 0.95)
        out = ctl.step(1e6, 1.0, 150.0, 10.0, 0.95)
        assert isinstance(out, ControlOutput)
        for field, shape in shapes.items():
            assert np.shape(getattr(out, field)) == shape, (name, field)
        assert np.isfinite([out.u_p_v, out.u_m_v, out.w_nm_s]).all()


def test_unknown_controller_name_is_refused_with_the_names():
    with pytest.raises(ValueError, match=r"unknown controller .pid. \(one of full, sdre_pi"):
        make_controller("pid", None, None, 0.05, 0.9)


@pytest.mark.parametrize("name", ["gs_pi", "lqr_pi"])
def test_baseline_over_the_bus_in_lockstep_equals_its_simulation(paper, name):
    sc = dataclasses.replace(paper, duration_s=3.0, controller_name=name)
    loop, _, outcome, _ = run_over_virtual_bus(sc, lockstep=True)
    assert outcome.exit_code == 0 and outcome.ticks == sc.ticks
    sim = simulate(sc)
    np.testing.assert_array_equal(
        np.array(loop.trace.control), sim.trace[:, : len(CONTROL_COLUMNS)]
    )


def test_sdre_pi_has_no_compensation_and_lqr_pi_a_fixed_gain(paper):
    sdre = make_controller("sdre_pi", paper.model, paper.controller, paper.t_s_s, 0.95)
    lqr = make_controller("lqr_pi", paper.model, paper.controller, paper.t_s_s, 0.95)
    gains = []
    for k in range(20):
        a = sdre.step(1e6 * k, 0.5 * k, 120.0 + 3 * k, k, 0.95)
        b = lqr.step(1e6 * k, 0.5 * k, 120.0 + 3 * k, k, 0.95)
        assert a.u_dc_v == 0.0 and a.k_v == (0.0, 0.0) and b.u_dc_v == 0.0
        gains.append(b.k_w)
    np.testing.assert_array_equal(np.array(gains), np.tile(gains[0], (20, 1)))


def test_lqr_gain_is_python_controls_dlqr_at_the_nominal_point(paper):
    import control

    w = paper.controller
    m = design_model(*nominal_point(paper.model), paper.t_s_s, paper.model)
    k, _, _ = control.dlqr(m.a_wd, m.b_wd[:, None], np.diag(w.q_feedback()), w.r_feedback())
    np.testing.assert_allclose(lqr_gain(paper.model, w, paper.t_s_s), k[0], rtol=1e-6)


def test_gain_schedule_meets_its_tuning_rule_at_every_grid_point(paper):
    """Ms ≤ 1.7 and a stable sampled loop at each point, recomputed here by brute force."""
    tuning = PiTuning.of(paper.controller)
    g = gain_schedule(paper.model, paper.t_s_s, tuning)
    theta = np.linspace(1e-4, np.pi, 5000)
    z = np.exp(1j * theta)
    for i, a_m in enumerate(g.alpha_m):
        for j, w_p in enumerate(g.omega_p_rad_per_s):
            kp, ki = g.k_p_v_per_nm[i, j], g.k_i_v_per_nm_s[i, j]
            assert kp > 0 and ki > 0
            a, b, c = linearised_plant(a_m, w_p, tuning.trim_torque_nm, paper.model)
            a_d, b_d = zoh(a, b, paper.t_s_s)
            resolvent = z[:, None, None] * np.eye(3) - a_d
            plant = np.linalg.solve(resolvent, np.tile(b_d, (len(z), 1))[..., None])[..., 0] @ c
            loop = (kp + ki * paper.t_s_s * z / (z - 1)) * plant
            assert np.abs(1 / (1 + loop)).max() <= tuning.max_sensitivity * 1.01
    # scheduled: the gains fall as the torque per Δp (α_M) and the pump gain (ω_P) rise
    assert (np.diff(g.k_p_v_per_nm, axis=1) < 0).all()
    assert g.k_p_v_per_nm[0, 0] > 3 * g.k_p_v_per_nm[-1, -1]


def test_gain_scheduled_pi_does_not_wind_up_at_the_limit(paper):
    """Velocity form: held at +10 V by a torque it cannot reach, it leaves the limit on
    the first tick the error turns."""
    pi = GainScheduledPi(paper.model, paper.controller, paper.t_s_s, 0.95)
    for _ in range(200):
        out = pi.step(0.0, 0.0, 150.0, 45.0, 0.95)
    assert out.u_p_v == paper.model.u_p_limit_v and not out.integrated
    dp_over = 50.0 / (paper.model.v_m_m3_per_rad * np.sin(paper.model.alpha_m_max_rad * 0.95))
    out = pi.step(dp_over, 0.0, 150.0, 45.0, 0.95)
    k_p, k_i = pi.schedule.gains(0.95, 150.0)
    # from the limit itself: nothing of the 200 ticks' error was stored beyond it
    expected = paper.model.u_p_limit_v + k_p * (-5.0 - 45.0) + k_i * paper.t_s_s * -5.0
    assert out.u_p_v == pytest.approx(expected, rel=1e-9) and out.u_p_v < 9.5


def test_cli_names_the_bad_controller_by_option_and_by_file_key(tmp_configs):
    scenario = tmp_configs / "scenarios" / "named.toml"
    scenario.write_text('[scenario]\nbase = "paper.toml"\nname = "named"\nduration_s = 0.5\n'
                        '[controller]\nname = "pid"\ngain = 1\n')  # fmt: skip
    run = [sys.executable, "-m", "rigctl.cli", "sim"]
    by_file = subprocess.run([*run, str(scenario)], capture_output=True, text=True, timeout=120)
    assert by_file.returncode == 2
    assert f"{scenario}:controller.gain: unknown key" in by_file.stderr
    scenario.write_text(scenario.read_text().replace("gain = 1\n", ""))
    by_file = subprocess.run([*run, str(scenario)], capture_output=True, text=True, timeout=120)
    assert by_file.returncode == 2
    assert f"{scenario}:controller.name: unknown controller 'pid' (one of full," in by_file.stderr
    by_option = subprocess.run([*run, str(scenario), "--controller", "lqr"], capture_output=True,
                               text=True, timeout=120)  # fmt: skip
    assert by_option.returncode == 2
    assert "--controller: unknown controller 'lqr'" in by_option.stderr


def test_scenario_controller_name_selects_the_controller(tmp_configs, tmp_path):
    scenario = tmp_configs / "scenarios" / "named.toml"
    scenario.write_text('[scenario]\nbase = "paper.toml"\nname = "named"\nduration_s = 3\n'
                        '[controller]\nname = "gs_pi"\n')  # fmt: skip
    report = tmp_path / "r.json"
    done = subprocess.run([sys.executable, "-m", "rigctl.cli", "sim", str(scenario), "--report",
                           str(report)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "named: 60 ticks (gs_pi)," in done.stdout
    # the PI has no compensation and a k_w of the form [0, K_P f_c, -K_I]: no u_DC at all
    assert json.loads(report.read_text())["torque_rms_error_nm"] > 1.0


def test_compare_writes_a_table_keyed_by_controller(tmp_configs, tmp_path):
    scenario = tmp_configs / "scenarios" / "short.toml"
    scenario.write_text('[scenario]\nbase = "paper.toml"\nname = "short"\nduration_s = 3\n')
    report = tmp_path / "cmp.json"
    done = subprocess.run(
        [sys.executable, "-m", "rigctl.cli", "compare", str(scenario), "--controllers",
         "full,gs_pi", "--report", str(report), "--plot", str(tmp_path / "fig")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(report.read_text())
    assert set(doc["controllers"]) == {"full", "gs_pi"}
    assert set(doc["controllers"]["gs_pi"]["short"]) == set(METRIC_KEYS)
    ratio = doc["ratios"]["full/gs_pi"]["short"]
    full, pi = doc["controllers"]["full"]["short"], doc["controllers"]["gs_pi"]["short"]
    assert ratio["torque_rms_error_nm"] == full["torque_rms_error_nm"] / pi["torque_rms_error_nm"]
    floor = doc["ratios"]["step_floor/gs_pi"]["short"]["torque_rms_error_whole_run_nm"]
    assert floor == pi["torque_rms_step_floor_whole_run_nm"] / pi["torque_rms_error_whole_run_nm"]
    assert "step floor (each step's size at its first tick, set before it was known)" in done.stdout
    assert (tmp_path / "fig" / "compare_short.png").stat().st_size > 10_000
    assert "full/gs_pi RMS ratio" in done.stdout
    bad = subprocess.run([sys.executable, "-m", "rigctl.cli", "compare", str(scenario),
                          "--controllers", "full,full,x"], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert bad.returncode == 2
    assert "--controllers: unknown controller 'x'" in bad.stderr
    assert "names a controller twice" in bad.stderr


def test_run_refuses_to_certify_a_baseline_before_the_bus_opens():
    """The certificate (rigctl verify) is of the full structure: a baseline that must be
    certified (a CAN adapter, or --require-certificate) is refused, nothing on the bus."""
    done = subprocess.run(
        [sys.executable, "-m", "rigctl.cli", "run", "--scenario", "configs/scenarios/paper.toml",
         "--bus", "virtual:refused", "--require-certificate", "--controller", "gs_pi"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert "the certificate covers the full structure only, not gs_pi" in done.stderr
    assert "paper on" not in done.stdout


def test_a_baseline_chosen_by_option_records_its_name_and_replays_bit_exact(tmp_path):
    """--controller overrides the files' [controller] name: the recording keeps the name,
    and replay rebuilds that controller (not the files' default)."""
    from rigctl.params import load_scenario
    from rigctl.recording.reader import read_recording
    from rigctl.recording.writer import McapSink
    from rigctl.replay import replay

    from .test_telemetry_mcap import short_scenario

    sc = dataclasses.replace(load_scenario(short_scenario(tmp_path, 2.0)), controller_name="gs_pi")
    sink = McapSink(tmp_path / "run.mcap", sc, lockstep=True)
    _, _, outcome, _ = run_over_virtual_bus(sc, sink, lockstep=True)
    sink.close()
    assert outcome.exit_code == 0, outcome.message
    result = replay(read_recording(tmp_path / "run.mcap"))
    assert result.exit_code == 0, result.report()
    assert result.ticks == sc.ticks


def test_the_pi_tuning_comes_from_the_controller_file(paper):
    """[gain_scheduled_pi] sets the grid, and a lower peak sensitivity there gives smaller
    gains at every grid point (the rule takes the highest crossover it allows)."""
    shipped = gain_schedule(paper.model, paper.t_s_s, PiTuning.of(paper.controller))
    coarse = dataclasses.replace(paper.controller, gs_grid_alpha_m=3, gs_grid_omega_p=2)
    assert gain_schedule(paper.model, paper.t_s_s, PiTuning.of(coarse)).k_p_v_per_nm.shape == (3, 2)
    tighter = dataclasses.replace(paper.controller, gs_max_sensitivity=1.3)
    g = gain_schedule(paper.model, paper.t_s_s, PiTuning.of(tighter))
    np.testing.assert_array_equal(g.alpha_m, shipped.alpha_m)
    assert (g.k_i_v_per_nm_s < shipped.k_i_v_per_nm_s).all()
