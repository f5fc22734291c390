"""The base chain of scenarios and rig profiles (rigctl.toml_base): a circle, a base that is
not a file name and a missing base are told at file:HEAD.base, in either format."""

import pytest

from drivers.profile import ProfileError, load_profile
from rigctl.params import ConfigError, load_scenario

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
