"""Configuration files: the shipped ones load; every broken one is refused at load time
with one problem a line, each naming file:table.key and the allowed range."""

import dataclasses
import math
import re

import pytest

from drivers.codec import U_P_SIGNAL, signal
from rigctl.params import (
    ConfigError,
    ControllerParams,
    RigParams,
    SafetyParams,
    load_controller,
    load_controller_file,
    load_rig,
    load_scenario,
)

from .conftest import SCENARIOS


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load(path):
    sc = load_scenario(path)
    assert sc.ticks * sc.t_s_s == pytest.approx(sc.duration_s)
    assert sc.t_s_s == (0.001 if sc.name == "paper_1khz" else 0.05)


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


def refusal(path, load=load_scenario) -> list[str]:
    """The problems loading ``path`` reports (it must be refused), one a line."""
    with pytest.raises(ConfigError) as info:
        load(path)
    lines = str(info.value).splitlines()
    assert list(info.value.problems) == lines
    return lines


def only(lines: list[str]) -> str:
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("c_h_m3_per_pa = 2.0e-12", "c_h_m3_per_pa = 2.0e-12\nc_h = 1.0", r"rig\.toml:hydraulics\.c_h: unknown key"),
        ("j_v_kg_m2 = 1.5", 'j_v_kg_m2 = "heavy"', r"rig\.toml:mechanics\.j_v_kg_m2: expected a number in \[0\.0001, 20\] kg·m², got 'heavy'"),
        ("j_v_kg_m2 = 1.5", "j_v_kg_m2 = -1.5", r"rig\.toml:mechanics\.j_v_kg_m2: -1\.5 is outside"),
        ("j_v_kg_m2 = 1.5", "j_v_kg_m2 = true", r"rig\.toml:mechanics\.j_v_kg_m2: expected a number"),
        ("j_v_kg_m2 = 1.5", "j_v_kg_m2 = nan", r"rig\.toml:mechanics\.j_v_kg_m2: expected a finite number"),
        ("dp_max_pa = 3.5e7", "dp_max_pa = 3.5e7\n[again]\nt_up_s = 0.2", r"rig\.toml:again\.t_up_s: unknown key \(t_up_s belongs in \[pump\]\)"),
        ("t_up_s = 0.1\n", "", r"rig\.toml:pump\.t_up_s: missing \(a number in \[0\.005, 2\] s\)"),
        ("[pump]", "[pump", r"rig\.toml: not valid TOML"),
        ("omega_p_min_rad_per_s = 100.0", "omega_p_min_rad_per_s = 190.0", r"rig\.toml:envelope\.omega_p_min_rad_per_s: 190\.0 must be below omega_p_max_rad_per_s"),
    ],
)  # fmt: skip
def test_bad_rig_file_names_file_and_key(tmp_configs, old, new, message):
    edit(tmp_configs / "rig.toml", old, new)
    assert re.search(message, only(refusal(tmp_configs / "rig.toml", load_rig)))


def test_bad_controller_file(tmp_configs):
    edit(tmp_configs / "controller.toml", "dare_max_iter = 60", "dare_max_iter = 6.5")
    line = only(refusal(tmp_configs / "controller.toml", load_controller))
    assert re.search(
        r"controller\.toml:riccati\.dare_max_iter: expected an integer in \[1, 1000\] iterations",
        line,
    )


def test_pi_phase_margins_out_of_order_are_refused_naming_the_key(tmp_configs):
    edit(tmp_configs / "controller.toml", "gs_phase_margin_min_deg = 30.0",
         "gs_phase_margin_min_deg = 85.0")  # fmt: skip
    line = only(refusal(tmp_configs / "controller.toml", load_controller))
    assert line.endswith("controller.toml:gain_scheduled_pi.gs_phase_margin_min_deg: 85.0 "
                         "must not exceed gs_phase_margin_max_deg (80.0)")  # fmt: skip


# -------------------------------------------------------------- the cases, by name


def scenario_case(tmp_configs, old, new, name="paper.toml"):
    path = tmp_configs / "scenarios" / name
    edit(path, old, new)
    return path


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_duration_nan_or_inf_is_refused(tmp_configs, value):
    path = scenario_case(tmp_configs, "duration_s = 80.0", f"duration_s = {value}")
    line = only(refusal(path))
    assert line.startswith(f"{path}:scenario.duration_s: expected a number in [0.05, 86400] s")


def test_duration_true_is_refused_not_taken_as_one_second(tmp_configs):
    path = scenario_case(tmp_configs, "duration_s = 80.0", "duration_s = true")
    assert f"{path}:scenario.duration_s: expected a number in" in only(refusal(path))


def test_t_s_s_true_is_refused(tmp_configs):
    path = scenario_case(tmp_configs, "t_s_s = 0.05", "t_s_s = true")
    assert only(refusal(path)).startswith(
        f"{path}:scenario.t_s_s: expected a number in [0.001, 0.5] s"
    )


def test_t_s_that_is_not_a_list_is_refused(tmp_configs):
    path = scenario_case(tmp_configs, "t_s   = [0.0, 4.0,  10.0", "t_s   = 4.0\nx = [10.0")
    lines = refusal(path)
    assert any(
        line.startswith(f"{path}:reference.tau_m_nm.t_s: expected a non-empty list")
        for line in lines
    )


def test_rig_5_is_refused(tmp_configs):
    path = scenario_case(tmp_configs, 'name = "paper"', 'name = "paper"\nrig = 5')
    assert only(refusal(path)) == f"{path}:scenario.rig: expected a file name, got 5"


def test_top_level_fault_5_is_refused_naming_fault(tmp_configs):
    path = scenario_case(tmp_configs, "[scenario]", "fault = 5\n[scenario]")
    assert only(refusal(path)) == f"{path}:fault: expected [[fault]] tables, got 5"


@pytest.mark.parametrize(
    ("reference", "old", "new", "key", "allowed"),
    [
        ("tau_m_nm", "value = [0.0, 20.0,", "value = [0.0, 500.0,", "reference.tau_m_nm", "is beyond the motor's ±148.6 N·m there (V_M sin(α_Mmax α_M) Δp_max at α_M = 0.95"),
        ("tau_m_nm", "value = [0.0, 20.0,", "value = [0.0, nan,", "reference.tau_m_nm.value[1]", "expected a finite number"),
        ("alpha_m", "value = [0.95, 0.95,", "value = [5.0, 0.95,", "reference.alpha_m.value[0]", "5.0 is outside [ε_M, min(1, k_M u_M,limit)] = [0.25, 1]"),
        ("alpha_m", "value = [0.95, 0.95,", "value = [0.0, 0.95,", "reference.alpha_m.value[0]", "0.0 is outside [ε_M"),
        ("alpha_m", "value = [0.95, 0.95,", "value = [inf, 0.95,", "reference.alpha_m.value[0]", "expected a finite number"),
        ("omega_p", "value = [150.0, 150.0,", "value = [0.0, 150.0,", "reference.omega_p_rad_per_s.value[0]", "outside the rig's envelope [100, 190] rad/s"),
        ("omega_p", "value = [150.0, 150.0,", "value = [-5.0, 150.0,", "reference.omega_p_rad_per_s.value[0]", "outside the rig's envelope"),
        ("omega_p", "value = [150.0, 150.0,", "value = [1e4, 150.0,", "reference.omega_p_rad_per_s.value[0]", "10000.0 is outside the rig's envelope"),
    ],
)  # fmt: skip
def test_reference_outside_its_envelope_is_refused(tmp_configs, reference, old, new, key, allowed):
    path = scenario_case(tmp_configs, old, new)
    line = only(refusal(path))
    assert line.startswith(f"{path}:{key}: ") and allowed in line


def test_torque_envelope_is_checked_between_knots(tmp_configs):
    """α_M blends down to ε_M while τ stays high: no knot of either is out of range, yet
    between them the torque exceeds what the smaller angle gives."""
    path = tmp_configs / "scenarios" / "ramp.toml"
    path.write_text(
        '[scenario]\nname = "ramp"\nduration_s = 10.0\nt_s_s = 0.05\nseed = 1\n'
        "[reference.alpha_m]\nt_s = [0.0, 5.0, 10.0]\nvalue = [1.0, 0.25, 0.25]\n"
        "[reference.tau_m_nm]\nt_s = [0.0, 2.0, 10.0]\nvalue = [0.0, 60.0, 30.0]\n"
        "[reference.omega_p_rad_per_s]\nt_s = [0.0]\nvalue = [150.0]\n"
    )
    line = only(refusal(path))
    assert line.startswith(f"{path}:reference.tau_m_nm: ") and "beyond the motor's" in line
    t = float(re.search(r"at t = ([\d.]+) s", line)[1])
    assert 2.0 < t < 5.0
    path.write_text(path.read_text().replace("[0.0, 60.0, 30.0]", "[0.0, 40.0, 30.0]"))
    assert load_scenario(path).tau_m_ref_nm(2.0) == 40.0  # within the envelope throughout


def test_scenario_that_is_a_directory_is_refused(tmp_path):
    (tmp_path / "dir.toml").mkdir()
    assert (
        only(refusal(tmp_path / "dir.toml"))
        == f"{tmp_path / 'dir.toml'}: a directory, not a configuration file"
    )


def test_scenario_that_is_not_utf8_is_refused(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('[scenario]\nname = "Übung"\n'.encode("latin-1"))
    assert only(refusal(path)) == f"{path}: not UTF-8 text (byte 0xdc at offset 19)"


def test_duration_shorter_than_one_tick_is_refused(tmp_configs):
    path = scenario_case(tmp_configs, "duration_s = 80.0", "duration_s = 0.02")
    assert only(refusal(path)).startswith(
        f"{path}:scenario.duration_s: expected a number in [0.05, 86400] s (at least one tick), got 0.02"
    )


def test_u_p_limit_99_is_refused_with_the_dbc_range(tmp_configs):
    edit(tmp_configs / "rig.toml", "u_p_limit_v = 10.0", "u_p_limit_v = 99")
    sig = signal(*U_P_SIGNAL)
    line = only(refusal(tmp_configs / "rig.toml", load_rig))
    assert line == (
        f"{tmp_configs / 'rig.toml'}:pump.u_p_limit_v: 99.0 is outside the allowed range "
        f"[1, 10] V (the DBC's SERVO_P_CMD.U_P_V carries [{sig.minimum:g}, {sig.maximum:g}])"
    )


def test_stale_ticks_100_is_refused(tmp_configs):
    edit(tmp_configs / "controller.toml", "stale_ticks = 2", "stale_ticks = 100")
    line = only(refusal(tmp_configs / "controller.toml", load_controller))
    assert line.endswith("safety.stale_ticks: 100 is outside the allowed range [1, 10] ticks")


def test_stale_ticks_longer_than_the_blind_limit_is_refused(tmp_configs):
    """10 ticks are allowed at 50 ms (0.5 s); at 0.1 s they leave the rig unwatched 1 s."""
    edit(tmp_configs / "controller.toml", "stale_ticks = 2", "stale_ticks = 10")
    load_scenario(tmp_configs / "scenarios" / "paper.toml")
    path = scenario_case(tmp_configs, "t_s_s = 0.05", "t_s_s = 0.1")
    assert only(refusal(path)) == (
        f"{tmp_configs / 'scenarios' / '..' / 'controller.toml'}:safety.stale_ticks: 10 ticks of 0.1 s "
        "leave the rig unwatched for 1 s; at most 0.5 s (stale_ticks <= 5)"
    )


def test_safe_ramp_0_001_is_refused(tmp_configs):
    edit(
        tmp_configs / "controller.toml",
        "safe_ramp_u_p_v_per_s = 0.0",
        "safe_ramp_u_p_v_per_s = 0.001",
    )
    line = only(refusal(tmp_configs / "controller.toml", load_controller))
    assert line.endswith(
        "safety.safe_ramp_u_p_v_per_s: 0.001 is outside the allowed range 0 or [5, 1000] V/s"
    )


def test_j_v_900_is_refused(tmp_configs):
    edit(tmp_configs / "rig.toml", "j_v_kg_m2 = 1.5", "j_v_kg_m2 = 900")
    line = only(refusal(tmp_configs / "rig.toml", load_rig))
    assert line.endswith(
        "mechanics.j_v_kg_m2: 900.0 is outside the allowed range [0.0001, 20] kg·m²"
    )


def test_t_s_of_1_s_is_refused_before_the_design_diverges(tmp_configs):
    """T_s = 1 s made the warm-up's Riccati solve fail. It is beyond the blind limit; and
    within it, a T_s at or above 2 T_uP puts Euler's servo pole 1 - T_s/T_uP outside the
    unit circle."""
    path = scenario_case(tmp_configs, "t_s_s = 0.05", "t_s_s = 1.0")
    assert (
        only(refusal(path))
        == f"{path}:scenario.t_s_s: expected a number in [0.001, 0.5] s, got 1.0"
    )
    edit(path, "t_s_s = 1.0", "t_s_s = 0.2")
    assert (
        f"{path}:scenario.t_s_s: 0.2 s: must be below 2 min(T_uP, T_uM) = 0.2 s (beyond, Euler's servo pole is unstable)"
        in refusal(path)
    )
    edit(path, "t_s_s = 0.2", "t_s_s = 0.19")
    assert load_scenario(path).t_s_s == 0.19


def test_missing_key_names_its_table(tmp_configs):
    edit(tmp_configs / "controller.toml", "sigma_tau_u_nm = 0.5\n", "")
    assert only(refusal(tmp_configs / "controller.toml", load_controller)).endswith(
        "controller.toml:observer.sigma_tau_u_nm: missing (a number in [1e-06, 100] N·m)"
    )


def test_every_problem_is_reported_in_one_pass(tmp_configs):
    """Three files, eight problems: one ConfigError lists them all."""
    edit(tmp_configs / "rig.toml", "j_v_kg_m2 = 1.5", "j_v_kg_m2 = 900")
    edit(tmp_configs / "rig.toml", "eps_m = 0.25\n", "")
    edit(tmp_configs / "controller.toml", "stale_ticks = 2", "stale_ticks = true")
    path = tmp_configs / "scenarios" / "paper.toml"
    for old, new in [
        ("seed = 1", "seed = -1\nspeed = 3"),
        ("duration_s = 80.0", "duration_s = nan"),
        ("value = [150.0, 150.0,", 'value = ["fast", 150.0,'),
        (
            "[reference.alpha_m]",
            "[[fault]]\nname = 'babble'\ntarget = 'DP_SENSOR'\nstart_s = 1\nduration_s = 1\nparam = 1e9\n[reference.alpha_m]",
        ),
    ]:
        edit(path, old, new)
    keys = [re.match(r"(.*?\.toml):(\S+): ", line).groups() for line in refusal(path)]
    assert sorted(keys) == sorted(
        [
            (str(path), "scenario.seed"),
            (str(path), "scenario.speed"),
            (str(path), "scenario.duration_s"),
            (str(path), "reference.omega_p_rad_per_s.value[0]"),
            (str(path), "fault[0].param"),
            (str(path.parent / "../rig.toml"), "mechanics.j_v_kg_m2"),
            (str(path.parent / "../rig.toml"), "motor.eps_m"),
            (str(path.parent / "../controller.toml"), "safety.stale_ticks"),
        ]
    )


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("seed = 1", "seed = -1", r"paper\.toml:scenario\.seed: expected an integer >= 0, got -1"),
        ("seed = 1", "seed = 1.5", r"paper\.toml:scenario\.seed: expected an integer >= 0"),
        ('name = "paper"', "name = 7", r"paper\.toml:scenario\.name: expected a non-empty string, got 7"),
        ("t_s_s = 0.05", "", r"paper\.toml:scenario\.t_s_s: missing \(a number in \[0\.001, 0\.5\] s\)"),
        ("[reference.alpha_m]", "[reference.alpha_p]", r"paper\.toml:reference\.alpha_p: unknown reference"),
        ("value = [0.95, 0.95, 0.7,", "value = [0.95, 0.7,", r"reference\.alpha_m\.value: 9 values for 10 knot times"),
        ("t_s   = [0.0, 8.0, 12.0,", "t_s   = [0.0, 12.0, 8.0,", r"reference\.alpha_m\.t_s\[2\]: knot times must increase strictly"),
        ("t_s   = [0.0, 8.0, 12.0,", "t_s   = [0.0, true, 12.0,", r"reference\.alpha_m\.t_s\[1\]: expected a finite number"),
        ("[scenario]", "plant = [1]\n[scenario]", r"paper\.toml:plant: expected a \[plant\] table"),
        ("[scenario]", "[extra]\n[scenario]", r"paper\.toml:extra: unknown section"),
    ],
)  # fmt: skip
def test_bad_scenario_file(tmp_configs, old, new, message):
    path = scenario_case(tmp_configs, old, new)
    assert any(re.search(message, line) for line in refusal(path))


def test_reference_that_is_not_a_table_is_refused(tmp_configs):
    path = tmp_configs / "scenarios" / "child.toml"
    path.write_text('reference = 5\n[scenario]\nbase = "paper.toml"\nname = "child"\n')
    assert only(refusal(path)) == f"{path}:reference: expected a [reference] table, got 5"


def test_unknown_plant_override(tmp_configs):
    path = scenario_case(tmp_configs, "c_h_m3_per_pa = 2.4e-12", "c_h = 2.4e-12", "mismatch.toml")
    assert only(refusal(path)) == f"{path}:plant.c_h: unknown plant parameter"


def test_plant_override_out_of_range(tmp_configs):
    path = scenario_case(
        tmp_configs, "c_h_m3_per_pa = 2.4e-12", "c_h_m3_per_pa = 2.4e-6", "mismatch.toml"
    )
    assert (
        only(refusal(path))
        == f"{path}:plant.c_h_m3_per_pa: 2.4e-06 is outside the allowed range [1e-14, 1e-10] m³/Pa"
    )


# -------------------------------------------------------------- every declared range


def toml_number(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def cases(cls):
    """(field, table, the values just outside its range, its range's ends): the next
    floats (or integers) beyond each end, where the DBC may narrow the declared range."""
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "lo" not in meta:
            continue
        lo, hi = meta["lo"], meta["hi"]
        if meta["dbc"] is not None:
            sig = signal(*meta["dbc"])
            hi = min(hi, -sig.minimum, sig.maximum) if meta["symmetric"] else min(hi, sig.maximum)
            lo = lo if meta["symmetric"] else max(lo, sig.minimum)
        if isinstance(lo, int) and not isinstance(lo, float):
            yield f.name, meta["table"], [lo - 1, hi + 1], [lo, hi]
            continue
        first = lo
        outside = [
            math.nextafter(lo, -math.inf),
            math.nextafter(hi, math.inf),
        ]
        yield f.name, meta["table"], outside, [first, hi]


FILES = {
    RigParams: ("rig.toml", load_rig),
    ControllerParams: ("controller.toml", load_controller),
    SafetyParams: ("controller.toml", lambda path: load_controller_file(path)[1]),
}
CROSS = {
    "omega_p_min_rad_per_s",
    "omega_p_max_rad_per_s",
    "omega_m_min_rad_per_s",
    "omega_m_max_rad_per_s",
    "gs_phase_margin_min_deg",
    "gs_phase_margin_max_deg",
}


def set_value(path, name, value):
    lines = path.read_text().splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith(f"{name} ="))
    lines[i] = f"{name} = {value}"
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("cls", list(FILES), ids=lambda c: c.__name__)
def test_every_range_is_enforced_and_named_with_its_unit(tmp_configs, cls):
    """Sweep: for every parameter, values just outside its range are refused naming
    file:table.key and the range with its unit; its range's ends are accepted."""
    name_of_file, load = FILES[cls]
    path = tmp_configs / name_of_file
    shipped = path.read_text()
    for name, table, outside, inside in cases(cls):
        for value in outside:
            set_value(path, name, toml_number(value))
            line = only(refusal(path, load))
            assert line.startswith(f"{path}:{table}.{name}: ") and "allowed range" in line, line
            unit = {f.name: f.metadata.get("unit") for f in dataclasses.fields(cls)}[name]
            assert unit in line
            path.write_text(shipped)
        if name in CROSS:
            continue
        for value in inside:
            set_value(path, name, toml_number(value))
            assert getattr(load(path), name) == pytest.approx(value)
            path.write_text(shipped)


@pytest.mark.parametrize("cls", list(FILES), ids=lambda c: c.__name__)
def test_shipped_values_lie_inside_their_ranges(cls):
    """No shipped value had to change for the ranges: each is inside its range (or the
    documented 0 of an or_zero range)."""
    name_of_file, load = FILES[cls]
    params = load(SCENARIOS.parent / name_of_file)
    for name, _, _, inside in cases(cls):
        value = getattr(params, name)
        meta = {f.name: f.metadata for f in dataclasses.fields(cls)}[name]
        assert inside[0] <= value <= inside[1] or (meta["or_zero"] and value == 0), name
        assert math.isfinite(value)


def test_a_scenario_base_chain_merges_key_by_key_down_the_chain(tmp_path):
    """Three files: each key from the nearest file that gives it, [safety] merged too."""
    (tmp_path / "b.toml").write_text(
        f'[scenario]\nbase = "{SCENARIOS / "paper.toml"}"\nname = "b"\nduration_s = 3\n'
        f'rig = "{SCENARIOS.parent / "rig.toml"}"\n'
        f'controller = "{SCENARIOS.parent / "controller.toml"}"\n[safety]\nstale_ticks = 4\n'
    )
    (tmp_path / "a.toml").write_text('[scenario]\nbase = "b.toml"\nname = "a"\n')
    sc = load_scenario(tmp_path / "a.toml")
    paper = load_scenario(SCENARIOS / "paper.toml")
    assert (sc.name, sc.duration_s, sc.t_s_s) == ("a", 3.0, paper.t_s_s)
    assert sc.safety.stale_ticks == 4
