"""rigctl identify: the command sequences stay within their limits, the default experiment
within the rig's pressure limit, and the fit recovers plants it was not told."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigctl.cli import main
from rigctl.identify.experiment import from_recording, run_on_plant
from rigctl.identify.fit import FITTED, fit
from rigctl.identify.plan import load_experiment
from rigctl.identify.sequence import Limits, commands, parse_segments
from rigctl.params import ConfigError, load_rig, load_scenario
from rigctl.recording.reader import read_recording, recorded_scenario
from rigctl.sim import report, simulate

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
PRIOR = load_rig(CONFIGS / "rig.toml")
EXPERIMENT = load_experiment()


def drawn_plant(seed: int, spread: float = 0.3):
    """The shipped rig with every fitted parameter drawn within ±spread."""
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        PRIOR, **{n: getattr(PRIOR, n) * rng.uniform(1 - spread, 1 + spread) for n in FITTED}
    )


segment = st.fixed_dictionaries(
    {"s": st.floats(0.01, 3.0)},
    optional={"u_p_v": st.floats(-10.0, 10.0), "u_m_v": st.floats(-10.0, 10.0),
              "ramp": st.booleans(), "chirp_v": st.floats(0.0, 10.0),
              "chirp_hz": st.tuples(st.floats(0, 50), st.floats(0, 50)).map(list)},
)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(
    st.lists(segment, min_size=1, max_size=6),
    st.floats(0.1, 10.0),
    st.floats(-10.0, 0.0),
    st.floats(0.0, 10.0),
    st.floats(0.1, 100.0),
    st.floats(0.1, 100.0),
    st.tuples(st.floats(-12.0, 12.0), st.floats(-12.0, 12.0)),
)
def test_any_sequence_stays_within_its_limits(tables, u_p_max, u_m_min, u_m_max, rate_p,
                                              rate_m, start):  # fmt: skip
    limits = Limits(u_p_max, u_m_min, u_m_max, rate_p, rate_m)
    t_s = 0.05
    u = commands(parse_segments(tables, "test"), t_s, limits, start)
    assert np.isfinite(u).all()
    assert (np.abs(u[:, 0]) <= u_p_max + 1e-12).all()
    assert ((u[:, 1] >= u_m_min - 1e-12) & (u[:, 1] <= u_m_max + 1e-12)).all()
    first = np.clip(start, [-u_p_max, u_m_min], [u_p_max, u_m_max])
    steps = np.abs(np.diff(np.vstack((first, u)), axis=0))
    assert (steps <= np.array([rate_p, rate_m]) * t_s + 1e-9).all()


def test_a_sequence_holds_ramps_and_keeps_levels():
    limits = Limits(10.0, -10.0, 10.0, 1e4, 1e4)
    segs = parse_segments([{"s": 1.0, "u_p_v": 2.0, "u_m_v": 5.0},
                           {"s": 1.0, "u_p_v": 4.0, "ramp": True},
                           {"s": 0.5, "u_m_v": 1.0}], "test")  # fmt: skip
    u = commands(segs, 0.1, limits, start=(0.0, 0.0))
    assert u.shape == (25, 2)
    assert (u[:10] == [2.0, 5.0]).all()
    assert np.allclose(u[10:20, 0], 2.0 + 0.2 * np.arange(1, 11))  # linear to 4 V
    assert (u[10:20, 1] == 5.0).all() and (u[20:] == [4.0, 1.0]).all()  # a level kept


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("[[segment]]\nu_p_v = 1.0\n", "segment[0].s: missing"),
        ("[[segment]]\ns = 1.0\nu_p = 1.0\n", "segment[0].u_p: unknown key"),
        ("[[segment]]\ns = 1.0\nu_p_v = 'x'\n", "segment[0].u_p_v: 'x' is not a number"),
        ("[[segment]]\ns = 1.0\nchirp_hz = [1]\n", "segment[0].chirp_hz: [1] is not [f0, f1]"),
        ("[[segment]]\ns = 1.0\nramp = 1\n", "segment[0].ramp: 1 is not true or false"),
        ("", "segment: expected a non-empty array"),
    ],
)
def test_a_bad_experiment_names_file_and_key(tmp_path, text, problem):
    good = (CONFIGS / "identify.toml").read_text()
    head = good[: good.index("[[segment]]")]
    path = tmp_path / "exp.toml"
    path.write_text(head + text)
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert f"{path}:{problem}" in str(err.value)


def test_bad_limits_name_the_key(tmp_path):
    good = (CONFIGS / "identify.toml").read_text()
    path = tmp_path / "exp.toml"
    path.write_text(good.replace("u_m_min_v = 0.0", "u_m_min_v = 11.0")
                    .replace("omega_p_rad_per_s = [120.0, 170.0]", "omega_p_rad_per_s = []"))  # fmt: skip
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert f"{path}:limits.u_m_min_v: 11.0 is not a number in [-10, 10]" in str(err.value)
    assert f"{path}:experiment.omega_p_rad_per_s: [] is not a list" in str(err.value)


def test_the_default_experiment_stays_below_its_pressure_limit_over_the_draws():
    """configs/identify.toml's claim: every plant within ±30 % keeps |Δp| below the
    abort level, the box's worst corner (found over all 512) included."""
    high = ("t_up_s", "k_p_per_v", "j_v_kg_m2", "d_v_nm_s_per_rad", "coulomb_nm")
    corner = dataclasses.replace(
        PRIOR, **{n: getattr(PRIOR, n) * (1.3 if n in high else 0.7) for n in FITTED}
    )
    plants = [corner, *(drawn_plant(seed) for seed in range(40))]
    peaks = [float(np.abs(run_on_plant(EXPERIMENT, p, seed=1).dp_pa).max()) for p in plants]
    assert max(peaks) < EXPERIMENT.dp_abort_pa
    assert peaks[0] == max(peaks) and 2.0e7 < peaks[0] < 2.4e7  # the corner, as documented


@pytest.fixture(scope="module", params=[7, 12], ids=lambda seed: f"draw{seed}")
def identified(request):
    """A plant drawn within ±30 %, the default experiment on it, the fit from the prior."""
    true = drawn_plant(request.param)
    return true, fit(run_on_plant(EXPERIMENT, true, seed=request.param), PRIOR)


def test_every_parameter_of_a_drawn_plant_is_identified_within_5_percent(identified):
    true, result = identified
    for e in result.estimates:
        assert e.verdict == "identified", e
        assert abs(e.value / getattr(true, e.name) - 1) <= 0.05, e
    # the sensor noise, read from the residuals, is the virtual sensors' within 10 %
    assert result.dp_noise_pa == pytest.approx(true.dp_noise_pa, rel=0.1)
    assert result.omega_m_noise_rad_per_s == pytest.approx(true.omega_m_noise_rad_per_s, rel=0.1)


def test_a_controller_built_from_the_identified_rig_meets_the_paper_accuracy(identified):
    true, result = identified
    paper = load_scenario(CONFIGS / "scenarios" / "paper.toml")
    rep = report(simulate(dataclasses.replace(paper, model=result.rig, plant=true)))
    assert rep["torque_rms_error_nm"] <= 0.01 * rep["torque_range_nm"]  # the 1 % goal


def test_an_experiment_that_never_moves_the_motor_says_what_it_cannot_see(tmp_path):
    """u_M held at one level off its stops: T_uM is not seen at all, and without the
    known coefficient of the stop C_H, J_V and the servo gains can scale together."""
    good = (CONFIGS / "identify.toml").read_text()
    path = tmp_path / "exp.toml"
    path.write_text(good[: good.index("[[segment]]")].replace("[120.0, 170.0]", "[150.0]")
                    + "[[segment]]\ns = 1.0\nu_p_v = 0.0\nu_m_v = 6.0\n"
                    "[[segment]]\ns = 3.0\nu_p_v = 0.5\n[[segment]]\ns = 2.0\nu_p_v = 0.25\n")  # fmt: skip
    result = fit(run_on_plant(load_experiment(path), drawn_plant(8), seed=1), PRIOR)
    verdicts = {e.name: e.verdict for e in result.estimates}
    assert verdicts["t_um_s"] == "not identifiable"
    assert verdicts["c_h_m3_per_pa"] != "identified" and verdicts["j_v_kg_m2"] != "identified"
    # what is not identifiable keeps the prior's value in the rig written
    assert result.rig.t_um_s == PRIOR.t_um_s


def test_identify_from_a_recording_finds_the_plant_not_the_model(tmp_path, capsys):
    """A closed-loop run of the mismatch scenario (its plant has 20 % more C_H and leakage
    than the controller's model): the fit of its recording finds the plant's values."""
    rec_path, out = tmp_path / "mismatch.mcap", tmp_path / "identified.toml"
    scenario = CONFIGS / "scenarios" / "mismatch.toml"
    assert main(["sim", str(scenario), "--record", str(rec_path)]) == 0
    rec = read_recording(rec_path)
    data = from_recording(rec, recorded_scenario(rec).t_s_s)
    assert data.samples == load_scenario(scenario).ticks
    assert main(["identify", "--from", str(rec_path), "--rig-toml", str(out)]) == 0
    rig, plant = load_rig(out), load_scenario(scenario).plant
    assert plant.c_h_m3_per_pa == 1.2 * PRIOR.c_h_m3_per_pa
    for name in FITTED:
        assert getattr(rig, name) == pytest.approx(getattr(plant, name), rel=0.05), name
    text = out.read_text()
    assert text.startswith("# Identified by rigctl identify")
    assert f"the recording {rec_path}" in text
    assert "identified by rigctl identify, ±" in text
    assert "k_m_per_v" in capsys.readouterr().out


def test_identify_refuses_bad_input_with_exit_2(tmp_path, capsys):
    assert main(["identify", "--from", str(tmp_path / "none.mcap")]) == 2
    assert main(["identify", "--simulate", "--rig-toml", str(tmp_path / "x.txt")]) == 2
    assert main(["identify", "--from", str(tmp_path / "r.mcap"), "--plant", "p.toml"]) == 2
    err = capsys.readouterr().err
    assert "none.mcap" in err
    assert "--rig-toml" in err and "expected a .toml file" in err
    assert "--plant: only with --simulate" in err
