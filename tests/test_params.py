"""Configuration files: the shipped ones load; broken ones name the file and the key."""

import re

import pytest

from rigctl.params import ConfigError, load_controller, load_rig, load_scenario

from .conftest import SCENARIOS


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load(path):
    sc = load_scenario(path)
    assert sc.ticks * sc.t_s_s == pytest.approx(sc.duration_s)
    assert sc.t_s_s == 0.05


@pytest.mark.parametrize("name", ["paper", "mismatch", "mismatch_low"])
def test_study_scenarios_last_at_least_a_minute(name):
    assert load_scenario(SCENARIOS / f"{name}.toml").duration_s >= 60


def test_mismatch_changes_the_plant_only():
    sc = load_scenario(SCENARIOS / "mismatch.toml")
    assert sc.plant.c_h_m3_per_pa == pytest.approx(1.2 * sc.model.c_h_m3_per_pa)
    assert sc.plant.leak_m3_per_s_pa == pytest.approx(1.2 * sc.model.leak_m3_per_s_pa)
    assert sc.plant.j_v_kg_m2 == sc.model.j_v_kg_m2


def edit(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("c_h_m3_per_pa = 2.0e-12", "c_h_m3_per_pa = 2.0e-12\nc_h = 1.0", r"rig\.toml:hydraulics\.c_h: unknown key"),
        ("j_v_kg_m2 = 1.5", 'j_v_kg_m2 = "heavy"', r"rig\.toml:mechanics\.j_v_kg_m2: expected a number"),
        ("j_v_kg_m2 = 1.5", "j_v_kg_m2 = -1.5", r"rig\.toml:mechanics\.j_v_kg_m2: -1\.5 is outside"),
        ("eps_m = 0.25", "", r"rig\.toml: missing key\(s\) eps_m"),
        ("t_up_s = 0.1", "t_up_s = 0.1\n[again]\nt_up_s = 0.2", r"rig\.toml:again\.t_up_s: 't_up_s' already given"),
        ("[pump]", "[pump", r"rig\.toml: not valid TOML"),
    ],
)  # fmt: skip
def test_bad_rig_file_names_file_and_key(tmp_configs, old, new, message):
    edit(tmp_configs / "rig.toml", old, new)
    with pytest.raises(ConfigError, match=message):
        load_rig(tmp_configs / "rig.toml")


def test_bad_controller_file(tmp_configs):
    edit(tmp_configs / "controller.toml", "dare_max_iter = 60", "dare_max_iter = 6.5")
    with pytest.raises(
        ConfigError, match=r"controller\.toml:riccati\.dare_max_iter: expected an integer"
    ):
        load_controller(tmp_configs / "controller.toml")


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("seed = 1", "seed = -1", r"paper\.toml:scenario\.seed"),
        ("t_s_s = 0.05", "", r"paper\.toml:scenario\.t_s_s: missing"),
        ("[reference.alpha_m]", "[reference.alpha_p]", r"paper\.toml:reference\.alpha_p: unknown reference"),
        ("value = [0.95, 0.95, 0.7,", "value = [0.95, 0.7,", r"reference\.alpha_m: t_s and value"),
        ("t_s   = [0.0, 8.0, 12.0,", "t_s   = [0.0, 12.0, 8.0,", r"reference\.alpha_m\.t_s: knot times"),
    ],
)  # fmt: skip
def test_bad_scenario_file(tmp_configs, old, new, message):
    edit(tmp_configs / "scenarios" / "paper.toml", old, new)
    with pytest.raises(ConfigError, match=message):
        load_scenario(tmp_configs / "scenarios" / "paper.toml")


def test_unknown_plant_override(tmp_configs):
    edit(tmp_configs / "scenarios" / "mismatch.toml", "c_h_m3_per_pa = 2.4e-12", "c_h = 2.4e-12")
    with pytest.raises(
        ConfigError, match=re.escape("mismatch.toml:plant.c_h: unknown plant parameter")
    ):
        load_scenario(tmp_configs / "scenarios" / "mismatch.toml")
