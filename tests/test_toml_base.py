"""The base chain of scenarios and rig profiles (rigctl.toml_base): a circle, a base that is
not a file name and a missing base are told at file:HEAD.base, in either format."""

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers.profile import DEFAULT_PROFILE, ProfileError, load_profile
from rigctl.params import ConfigError, load_scenario

from .conftest import SCENARIOS

FORMATS = {"scenario": (load_scenario, ConfigError), "profile": (load_profile, ProfileError)}


@pytest.mark.parametrize("head", FORMATS)
@pytest.mark.parametrize(
    ("bases", "problem"),
    [
        ({"a": '"b.toml"', "b": '"a.toml"'}, "a.toml:{head}.base: circular base"),
        ({"a": '"a.toml"'}, "a.toml:{head}.base: circular base"),
        ({"a": "3"}, "a.toml:{head}.base: expected a file name, got 3"),
        ({"a": '""'}, "a.toml:{head}.base: expected a file name, got ''"),
        ({"a": "[1, 2]"}, "a.toml:{head}.base: expected a file name, got [1, 2]"),
        ({"a": '"none.toml"'}, "a.toml:{head}.base: {tmp}/none.toml: no such file"),
    ],
)
def test_a_base_that_cannot_be_followed_is_named(tmp_path, head, bases, problem):
    load, error = FORMATS[head]
    for name, base in bases.items():
        (tmp_path / f"{name}.toml").write_text(f"[{head}]\nbase = {base}\n")
    with pytest.raises(error) as err:
        load(tmp_path / "a.toml")
    assert problem.format(head=head, tmp=tmp_path) in str(err.value)


NAMES = ("a", "b", "c")
# a file's base: mostly the next file (c's next: a shipped file), else anything at all
BASES = st.sampled_from(["next"] * 6 + ['"a.toml"', '"c.toml"', '"none.toml"', '""', "3", "[1]",
                                        "{x = 1}", "end"])  # fmt: skip
EXTRA = st.sampled_from([""] * 6 + ["x = 1\n", "[x]\ny = 2\n", "frames = 3\n", "[signals]\n",
                                    "z = [\n"])  # fmt: skip
# a scenario's files are found next to it: the chain's end names the shipped ones
RIG_AND_CONTROLLER = (f'rig = "{SCENARIOS.parent / "rig.toml"}"\n'
                      f'controller = "{SCENARIOS.parent / "controller.toml"}"\n')  # fmt: skip


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(head=st.sampled_from(sorted(FORMATS)), bases=st.tuples(*[BASES] * 3),
       extras=st.tuples(*[EXTRA] * 3))  # fmt: skip
def test_any_chain_of_files_loads_or_is_refused_by_name(tmp_path_factory, head, bases, extras):
    """Chains of three files with bases that point anywhere (on, back, to themselves, to a
    shipped file, nowhere, not a string, none) and stray keys or broken TOML: the load
    either succeeds or raises the format's own error naming a file; never anything else."""
    load, error = FORMATS[head]
    shipped = {"scenario": SCENARIOS / "paper.toml", "profile": DEFAULT_PROFILE}[head]
    tmp = tmp_path_factory.mktemp("chain")
    for i, (name, base, extra) in enumerate(zip(NAMES, bases, extras, strict=True)):
        if base == "next" and i + 1 < len(NAMES):
            base = f'"{NAMES[i + 1]}.toml"'
        elif base == "next":  # the end of the chain: a shipped file
            base = f'"{shipped}"\n' + (RIG_AND_CONTROLLER if head == "scenario" else "")
        line = "" if base == "end" else f"base = {base}\n"
        (tmp / f"{name}.toml").write_text(f"{extra}[{head}]\n{line}")
    try:
        load(tmp / "a.toml")
    except error as exc:
        assert str(tmp) in str(exc) or str(shipped) in str(exc), exc
        event("refused")
    else:
        event("loaded")
