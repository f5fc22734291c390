"""The conventions every command of `rigctl` and `virtual-rig` keeps, as a new user meets
them: --version, help in plain text with every option explained, defaults that do not
depend on the working directory."""

import argparse
import re
import shutil
import subprocess
import sys
from importlib.metadata import version

import pytest

from rigctl.cli import build_parser
from rigctl.cli_common import plain_text
from rigctl.params import load_scenario

from . import cli_probe
from .conftest import SCENARIOS

# reStructuredText a help text must not show: roles and inline literals
MARKUP = re.compile(r":[a-z]+:`|``")


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {"rigctl": parser} | {f"rigctl {name}": p for name, p in sub.choices.items()}


@pytest.mark.parametrize(("program", "module"), [("rigctl", "rigctl.cli"),
                                                 ("virtual-rig", "virtual_rig.cli")])  # fmt: skip
def test_version_is_the_installed_packages(program, module):
    out = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout == f"{program} {version('rigctl')}\n"


def test_every_help_text_is_plain_text_and_every_option_has_one():
    helps = {name: p.format_help() for name, p in subcommands().items()}
    rig = cli_probe.virtual_rig(["--help"])
    assert rig.code == 0
    helps["virtual-rig"] = rig.stdout
    assert {"rigctl sim", "rigctl run", "rigctl demo", "rigctl verify", "rigctl replay",
            "rigctl compare", "rigctl campaign", "rigctl bench"} <= helps.keys()  # fmt: skip
    marked = {name: MARKUP.findall(text) for name, text in helps.items() if MARKUP.search(text)}
    assert not marked
    for name, parser in subcommands().items():
        silent = [a.option_strings or a.dest for a in parser._actions if not a.help]
        assert not silent, name


@pytest.mark.parametrize(
    ("text", "plain"),
    [
        ("``rigctl sim`` runs", "rigctl sim runs"),
        ("(:func:`~rigctl.recording.schema.tick_message`: x)", "(tick_message: x)"),
        ("a :class:`RigctlError`, a :py:meth:`the loop <rigctl.loop.run>`", "a RigctlError, a the loop"),
        ("``--out\nDIR``", "--out\nDIR"),
        ("no markup: 10 % and `x`", "no markup: 10 % and `x`"),
    ],
)  # fmt: skip
def test_plain_text_drops_roles_and_literals(text, plain):
    assert plain_text(text) == plain


def test_demos_default_scenario_is_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # was configs/scenarios/paper.toml, relative to the cwd
    args = build_parser().parse_args(["demo"])
    assert load_scenario(args.scenario).name == "paper"


def test_a_scenario_copied_without_its_rig_and_controller_names_file_and_key(tmp_path):
    copy = tmp_path / "paper.toml"
    shutil.copy(SCENARIOS / "paper.toml", copy)
    w = cli_probe.rigctl(["sim", str(copy)])
    assert w.code == 2 and w.stdout == ""
    assert w.problems() == [
        f"rigctl: {copy}:scenario.{key}: {tmp_path}/../{key}.toml: no such configuration file "
        f"(not given: the default ../{key}.toml, relative to the scenario)"
        for key in ("rig", "controller")
    ]
    copy.write_text(copy.read_text().replace("[scenario]\n", '[scenario]\nrig = "rig.toml"\n'))
    w = cli_probe.rigctl(["sim", str(copy)])
    assert w.problems()[0] == (
        f"rigctl: {copy}:scenario.rig: {tmp_path}/rig.toml: no such configuration file"
    )
