"""`rigctl config show`: the resolved configuration as TOML that reads back to every value
the scenario loaded."""

import dataclasses
import subprocess
import sys
import tomllib

import pytest

from rigctl.params import load_scenario

from .conftest import SCENARIOS
from .processes import ROOT


@pytest.mark.parametrize("name", ["paper.toml", "mismatch.toml"])
def test_every_resolved_value_reads_back(name):
    sc = load_scenario(SCENARIOS / name)
    out = subprocess.run([sys.executable, "-m", "rigctl.cli", "config", "show",
                          str(SCENARIOS / name)], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    doc = tomllib.loads(out.stdout)
    for key, params in (("model", sc.model), ("plant", sc.plant), ("controller", sc.controller)):
        flat = {k: v for table in doc[key].values() for k, v in table.items()}
        assert flat == dataclasses.asdict(params), key
    assert doc["safety"] == dataclasses.asdict(sc.safety)
    assert doc["scenario"]["tau_m_ref_nm"]["value"] == list(sc.tau_m_ref_nm.value)
    assert (doc["scenario"]["duration_s"], doc["scenario"]["controller"]) == (
        sc.duration_s,
        sc.controller_name,
    )
    assert (doc["plant"] != doc["model"]) == (sc.plant != sc.model)  # mismatch overrides shown


def test_a_missing_scenario_is_one_line_and_exit_2(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rigctl.cli", "config", "show",
                          str(tmp_path / "none.toml")], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 2
    assert (
        out.stderr == f"rigctl config show: {tmp_path / 'none.toml'}: no such configuration file\n"
    )
