"""The conventions every command of `rigctl` and `virtual-rig` keeps, as a new user meets
them: --version, help in plain text with every option explained, every output path
refused before the work starts and a write that fails after it in one line, Ctrl-C as
exit 130 in one line, defaults that do not depend on the working directory."""

import argparse
import re
import shutil
import signal
import subprocess
import sys
import time
from importlib.metadata import version

import pytest

from rigctl.cli import build_parser
from rigctl.cli_common import plain_text
from rigctl.params import load_scenario
from virtual_rig.cli import build_parser as build_rig_parser

from . import cli_probe
from .conftest import SCENARIOS
from .test_cli import refused, short

pytestmark = pytest.mark.realtime

# reStructuredText a help text must not show: roles and inline literals
MARKUP = re.compile(r":[a-z]+:`|``")


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands = {"rigctl": parser} | {f"rigctl {name}": p for name, p in sub.choices.items()}
    return commands | {"virtual-rig": build_rig_parser()}


@pytest.mark.parametrize(("program", "module"), [("rigctl", "rigctl.cli"),
                                                 ("virtual-rig", "virtual_rig.cli")])  # fmt: skip
def test_version_is_the_installed_packages(program, module):
    out = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout == f"{program} {version('rigctl')}\n"


def test_every_help_text_is_plain_text_and_every_option_has_one():
    helps = {name: p.format_help() for name, p in subcommands().items()}
    assert {"virtual-rig", "rigctl sim", "rigctl run", "rigctl demo", "rigctl verify", "rigctl replay",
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


def _short(tmp_configs) -> str:
    return str(short(tmp_configs))


# each command that writes files, with an output the run could never write
UNWRITABLE = {
    "sim --report": (["sim", _short, "--report", "/proc/x.json"], "--report /proc/x.json: cannot write: "),
    "sim --plot": (["sim", _short, "--plot", "/proc/x"], "--plot /proc/x: cannot write in /proc: "),
    "compare --report": (["compare", _short, "--report", "/proc/x.json"], "--report /proc/x.json: cannot write: "),
    "compare --plot": (["compare", _short, "--plot", "/proc/x"], "--plot /proc/x: cannot write in /proc: "),
    "campaign --out": (["campaign", _short, "--samples", "1", "--out", "/proc/x"], "--out /proc/x: cannot write in /proc: "),
    "replay --export": (["replay", "run.mcap", "--export", "/proc/x.log"], "--export /proc/x.log: cannot write: "),
    "export --to": (["export", "run.mcap", "--to", "/proc/x.log"], "--to /proc/x.log: cannot write: "),
    "verify --report": (["verify", "--report", "/proc/x.json"], "--report /proc/x.json: cannot write: "),
    "verify --plot": (["verify", "--plot", "/proc/x"], "--plot /proc/x: cannot write in /proc: "),
    "bench --json": (["bench", "--json", "/proc/x.json"], "--json /proc/x.json: cannot write: "),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(UNWRITABLE))
def test_an_unwritable_output_is_refused_before_the_work(tmp_configs, case):
    """Were tracebacks after the whole run (campaign, verify) or not checked at all."""
    argv, message = UNWRITABLE[case]
    w = refused(cli_probe.rigctl([a(tmp_configs) if callable(a) else a for a in argv]), message)
    assert w.stdout == ""
    (line,) = w.problems()
    command = case.split()[0]
    assert line.startswith(
        f"rigctl{f' {command}' if command in ('replay', 'export') else ''}: {message}"
    )


@pytest.mark.parametrize("command", ["sim", "compare"])
def test_a_report_that_fails_after_the_run_is_one_line_and_exit_74(tmp_configs, command):
    """/dev/full takes the probe (an open), then fails the write: the disk is full."""
    w = cli_probe.rigctl([command, _short(tmp_configs), "--report", "/dev/full"])
    assert w.code == 74, w.stderr
    assert w.stderr == "rigctl: --report /dev/full: No space left on device\n"


def test_a_run_whose_report_fails_still_exits_with_its_own_outcome(tmp_configs):
    """No rig: RIG_LOST (3) is the run's outcome, and the failed report is one more line."""
    w = cli_probe.rigctl(["run", "--scenario", _short(tmp_configs), "--bus", "virtual:x",
                          "--lockstep", "--rig-timeout", "0.3", "--report", "/dev/full"])  # fmt: skip
    assert w.code == 3, w.stderr
    assert "rigctl: --report /dev/full: No space left on device\n" in w.stderr
    assert "rigctl: error: no start: not armed within 0.3 s" in w.stderr
    assert "Traceback" not in w.stderr


def test_a_campaign_whose_table_cannot_be_written_names_the_file(tmp_configs, tmp_path):
    out = tmp_path / "out"
    (out / "runs.csv").mkdir(parents=True)  # passes the check of --out, fails the write
    done = subprocess.run([sys.executable, "-m", "rigctl.cli", "campaign", _short(tmp_configs),
                           "--samples", "1", "--controllers", "full", "--workers", "1",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 74, done.stderr
    assert done.stderr == f"rigctl: --out {out}: {out}/runs.csv: Is a directory\n"


# main() started, then the command's own work: the import of the CLI before it is not a
# command's (a Ctrl-C there is Python's)
STARTED = "import sys; from rigctl.cli import main; print('started', flush=True); sys.exit(main())"


def interrupted(argv: list[str], after_s: float = 0.5) -> subprocess.CompletedProcess:
    """``rigctl argv`` in a process of its own, sent SIGINT ``after_s`` into its main().

    SIGINT at its default in the child, as at a terminal: a test run started in the
    background by a shell (``.ci/run &``) ignores SIGINT, and its children inherit that,
    so Python would install no handler and the command would run to its end."""
    proc = subprocess.Popen([sys.executable, "-c", STARTED, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    assert proc.stdout.readline() == "started\n"
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def long_scenario(tmp_configs, duration_s: float = 3600.0) -> str:
    return str(short(tmp_configs, duration_s=duration_s))


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory):
    """A recording that takes seconds to replay: 300 s of the paper scenario, simulated."""
    tmp = tmp_path_factory.mktemp("recording")
    shutil.copytree(SCENARIOS.parent, tmp / "configs")
    path = tmp / "long.mcap"
    done = subprocess.run([sys.executable, "-m", "rigctl.cli", "sim", long_scenario(
        tmp / "configs", 300.0), "--record", str(path)], capture_output=True, text=True,
        timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return path


@pytest.mark.parametrize("command", ["sim", "compare", "campaign", "replay"])
def test_sigint_ends_a_long_command_with_130_in_one_line(command, tmp_configs, tmp_path, request):
    """Was a traceback (and a shell's 130 only by Python's own signal death)."""
    argv = {
        "sim": lambda: ["sim", long_scenario(tmp_configs)],
        "compare": lambda: ["compare", long_scenario(tmp_configs), "--controllers", "full"],
        "campaign": lambda: ["campaign", long_scenario(tmp_configs), "--samples", "2",
                             "--controllers", "full", "--workers", "1", "--out", str(tmp_path)],
        "replay": lambda: ["replay", str(request.getfixturevalue("long_recording"))],
    }[command]()  # fmt: skip
    done = interrupted(argv)
    interrupted_in_one_line(done)
    if command != "campaign":  # nothing else of theirs writes to stderr
        assert done.stderr == "rigctl: interrupted (SIGINT)\n"


def interrupted_in_one_line(done: subprocess.CompletedProcess) -> None:
    """Exit 130 with the one line; no traceback, nor anything ignored at exit (a line that
    Dask's own logging may add under load, a warning, is not the command's)."""
    assert done.returncode == 130, done.stderr
    assert "rigctl: interrupted (SIGINT)" in done.stderr.splitlines()
    assert "Traceback" not in done.stderr and "Exception" not in done.stderr, done.stderr


# A command that meets a SIGINT where Python drops its KeyboardInterrupt: inside a gc
# callback (as distributed's GCDiagnosis), or where a library swallows it. run_command must
# still end it as interrupted; the SIGINT comes from the command itself, so the case is exact.
SWALLOWED = {
    "gc callback": """
import gc, os, signal
def callback(phase, info):
    if phase == "start":
        gc.callbacks.remove(callback)
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(1000))  # the handler runs between these bytecodes, inside the callback
gc.callbacks.append(callback)
gc.collect()
""",
    "except BaseException": """
import os, signal, time
try:
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(1)
except BaseException:
    pass
""",
    "deferred": """
import os, signal
from rigctl import interrupt
with interrupt.deferred():
    os.kill(os.getpid(), signal.SIGINT)
    sum(range(1000))
""",
}


@pytest.mark.parametrize("where", SWALLOWED)
def test_a_sigint_that_a_library_swallowed_still_ends_the_command_with_130(where):
    command = "\n".join(["def command():", *(f"    {line}" for line in
                         SWALLOWED[where].strip().splitlines()), "    return 0"])  # fmt: skip
    script = f"import sys\nfrom rigctl.cli_common import run_command\n{command}\n" \
             "sys.exit(run_command('rigctl', command))"  # fmt: skip
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                       signal.SIG_DFL))  # fmt: skip
    assert done.returncode == 130, done.stderr
    assert done.stderr.splitlines()[-1] == "rigctl: interrupted (SIGINT)", done.stderr


def test_an_ignored_sigint_stays_ignored():
    """A job started in the background by a shell ignores SIGINT; run_command keeps that."""
    script = ("import os, signal, sys\nfrom rigctl.cli_common import run_command\n"
              "def command():\n    os.kill(os.getpid(), signal.SIGINT)\n    return 0\n"
              "sys.exit(run_command('rigctl', command))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                       signal.SIG_IGN))  # fmt: skip
    assert (done.returncode, done.stderr) == (0, "")


@pytest.mark.parametrize("after_s", [0.1, 0.4, 0.8, 1.2])
def test_sigint_while_the_campaigns_cluster_starts_ends_it_cleanly(tmp_configs, tmp_path, after_s):
    """A Ctrl-C in the middle of the LocalCluster's start left a cluster that distributed's
    exit hook could not close: a traceback after the one line."""
    done = interrupted(["campaign", long_scenario(tmp_configs), "--samples", "2", "--controllers",
                        "full", "--workers", "1", "--out", str(tmp_path)], after_s)  # fmt: skip
    interrupted_in_one_line(done)


def test_the_help_gives_examples_that_parse_and_every_exit_code():
    """`rigctl --help` ends with examples (each a command line rigctl's parser takes) and
    the exit codes, the safe-stop causes among them by their numbers."""
    import shlex

    from rigctl.runtime.safety import Cause

    text = build_parser().format_help()
    examples = text.split("examples:\n")[1].split("\n\n")[0].splitlines()
    assert len(examples) >= 5
    for line in examples:
        argv = shlex.split(line.strip().split("  ")[0])  # the command, not its comment
        assert argv[0] == "rigctl"
        build_parser().parse_args(argv[1:])  # exits 2 on a command that does not parse
    codes = text.split("exit codes:\n")[1]
    for cause in Cause:
        if cause is not Cause.NONE:
            assert f"  {int(cause):<4} " in codes, cause
    for code in ("0", "1", "2", "74", "130"):
        assert f"  {code:<4} " in codes


def test_a_reader_that_goes_away_ends_the_command_quietly():
    """`rigctl monitor | head -1`: a BrokenPipeError traceback; now 141 (128 + SIGPIPE)."""
    proc = subprocess.Popen([sys.executable, "-m", "rigctl.cli", "monitor", "--bus", "virtual:x",
                             "--duration", "5", "--every", "0.1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout.readline().startswith("rigctl monitor: on virtual:x, read only")
    proc.stdout.close()
    assert proc.wait(30) == 128 + signal.SIGPIPE
    assert proc.stderr.read() == ""
