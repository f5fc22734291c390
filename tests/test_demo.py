"""`rigctl demo` as a user runs it: two levels of processes (the demo in a private network
namespace when there is no vcan0, the rig beside the controller), stopped by a signal or
killed outright: the signal reaches the controller, which stops cleanly with its exit
code, and no process of the demo outlives it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rigctl.params import CONFIG_DIR

from .processes import ROOT

pytestmark = pytest.mark.realtime


def scenario_file(folder: Path, duration_s: float) -> Path:
    path = folder / "demo_signal.toml"
    path.write_text(
        f'[scenario]\nbase = "{CONFIG_DIR / "scenarios" / "paper.toml"}"\n'
        f'rig = "{CONFIG_DIR / "rig.toml"}"\ncontroller = "{CONFIG_DIR / "controller.toml"}"\n'
        f'name = "demo_signal"\nduration_s = {duration_s}\n'
    )
    return path


def processes_with(text: str) -> list[int]:
    """Pids whose command line mentions ``text`` (the test's own scenario file)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (
                    (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                )
            except OSError:
                continue
            if text in cmdline:
                pids.append(int(entry.name))
    return pids


def start_demo(tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    """The demo, running its scenario: returns once the controller has armed."""
    scenario = scenario_file(tmp_path, 30.0)
    demo = subprocess.Popen(
        [sys.executable, "-m", "rigctl.cli", "demo", "--scenario", str(scenario),
         "--rerun", f"save:{tmp_path}/demo.rrd"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True,
    )  # fmt: skip
    lines = []
    for line in demo.stdout:
        lines.append(line)
        if "Rerun recording" in line:  # the controller is about to arm
            break
    else:
        pytest.fail("the demo ended before it ran:\n" + "".join(lines))
    time.sleep(1.0)
    assert demo.poll() is None, "".join(lines)
    return demo, scenario


def wait_gone(text: str, within_s: float) -> list[int]:
    deadline = time.monotonic() + within_s
    while (left := processes_with(text)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_the_demo_stops_controller_and_rig(tmp_path, sig, code):
    demo, scenario = start_demo(tmp_path)
    assert len(processes_with(str(scenario))) >= 2  # the controller and the rig
    if sig == signal.SIGINT:
        os.killpg(demo.pid, sig)  # as a terminal's Ctrl-C: the whole foreground group
    else:
        demo.send_signal(sig)  # as a service manager: the parent alone
    out = demo.communicate(timeout=30)[0]
    assert demo.returncode == code, out
    assert "stopped on request" in out
    assert wait_gone(str(scenario), 10.0) == []


def test_a_killed_demo_leaves_no_process_behind(tmp_path):
    demo, scenario = start_demo(tmp_path)
    demo.kill()
    demo.wait(10)
    assert wait_gone(str(scenario), 15.0) == []
