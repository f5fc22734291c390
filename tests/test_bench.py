"""The wake-up path (sleep then spin), memory locked on fault, and ``rigctl bench``.

Timing is measured, never asserted: what these tests check is behaviour (which waits the
poll asks the bus for, which pages are resident, what the bench reports)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rigctl import bench
from rigctl.runtime.rig_io import RigInterface

from .processes import run

pytestmark = pytest.mark.realtime


def rigctl(argv, timeout_s=120):
    return run([sys.executable, "-m", "rigctl.cli", *argv], timeout_s)


class StepClock:
    """A clock that a receive moves on by the time it waited (at least 1 µs)."""

    def __init__(self, now_s: float = 0.0):
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


class SilentBus:
    """Nothing is ever received; each receive's timeout is kept and passes on the clock."""

    channel_info = "silent bus"

    def __init__(self, clock: StepClock):
        self.clock = clock
        self.timeouts: list[float] = []

    def recv(self, timeout=None):
        self.timeouts.append(timeout)
        self.clock.now_s += max(timeout, 1e-6)
        return None


@pytest.mark.parametrize("spin_s", [0.0, 5e-4])
def test_poll_sleeps_until_the_spin_then_polls_without_waiting(spin_s):
    clock = StepClock()
    bus = SilentBus(clock)
    RigInterface(bus, clock=clock).poll(until_s=0.05, spin_s=spin_s)
    assert bus.timeouts[0] == pytest.approx(0.05 - spin_s)
    if spin_s == 0.0:
        assert bus.timeouts == [pytest.approx(0.05)]  # one sleep: nothing queued after it
    else:
        spins = bus.timeouts[1:]
        assert spins and all(t < 1e-9 for t in spins)  # never a wait in the last spin_s
        assert len(spins) == pytest.approx(spin_s / 1e-6, abs=2)
    assert clock.now_s >= 0.05


@pytest.mark.parametrize("spin_s", [0.0, 2e-3])
def test_lockstep_polls_for_the_rigs_tick_without_waiting_for_the_spin(paper, spin_s):
    """In lockstep the rig answers within about a millisecond: the first spin_s after
    the sync are polled, then each wait is a sleep of up to WAIT_SLICE_S."""
    from rigctl.runtime.loop import WAIT_SLICE_S, ControlLoop
    from rigctl.runtime.safety import SafetyFault

    clock = StepClock()
    bus = SilentBus(clock)
    loop = ControlLoop(RigInterface(bus, clock=clock), paper, lockstep=True, spin_s=spin_s,
                       rig_timeout_s=0.2)  # fmt: skip
    with pytest.raises(SafetyFault, match=r"no samples of tick 1 within 0\.2 s"):
        loop._await_rig_tick(1, stop=lambda: False)
    polls = next(i for i, t in enumerate(bus.timeouts) if t > 0.0)
    assert polls == pytest.approx(spin_s / 1e-6, abs=2)
    waits = [t for t in bus.timeouts[polls:] if t > 0.0]
    assert waits[0] == pytest.approx(WAIT_SLICE_S) and sum(waits) >= 0.2 - spin_s


class LateRig(SilentBus):
    """Answers each receive with RIG_STATUS(tick) once ``answers_after_s[tick]`` have
    passed on the clock since ``synced_s``."""

    def __init__(self, clock: StepClock, answers_after_s: list[float]):
        super().__init__(clock)
        from drivers.codec import FrameCodec

        self.frames, self.answers_after_s, self.synced_s, self.tick = (
            FrameCodec(),
            answers_after_s,
            0.0,
            0,
        )

    def recv(self, timeout=None):
        due_s = self.synced_s + self.answers_after_s[self.tick]
        if due_s > self.clock.now_s + timeout:
            return super().recv(timeout)
        self.timeouts.append(timeout)
        self.clock.now_s = max(self.clock.now_s, due_s)
        return self.frames.encode("RIG_STATUS", {"RIG_TICK": self.tick, "RIG_VALVES_NEUTRAL": 0,
                                                  "RIG_FAULT_ACTIVE": 0})  # fmt: skip


def test_lockstep_spins_only_while_the_rig_answers_within_the_spin(paper):
    """A rig that took longer than the spin to answer (a slow guest, a crowded machine)
    is waited for asleep at the next tick, and spun for again once it answers in time."""
    from rigctl.runtime.loop import ControlLoop

    clock = StepClock()
    answers_after_s = [1e-3, 5e-3, 1e-3, 1e-3, 1e-3]  # the spin: 2 ms
    bus = LateRig(clock, answers_after_s)
    loop = ControlLoop(RigInterface(bus, clock=clock), paper, lockstep=True, spin_s=2e-3)
    spun = []
    for k in range(len(answers_after_s)):
        bus.tick, bus.synced_s, asked = k, clock.now_s, len(bus.timeouts)
        loop._await_rig_tick(k, stop=lambda: False)
        assert loop.rig.rig_tick == k
        spun.append(bus.timeouts[asked] == 0.0)
    assert spun == [True, True, False, True, True]


def test_the_spin_is_the_modes_unless_given(paper):
    from rigctl.runtime.loop import DEFAULT_SPIN_S, loop_spin_s
    from rigctl.runtime.realtime import LOCKSTEP_SPIN_S

    assert loop_spin_s(paper.t_s_s, lockstep=False) == DEFAULT_SPIN_S
    assert loop_spin_s(paper.t_s_s, lockstep=True) == LOCKSTEP_SPIN_S
    assert loop_spin_s(1e-3, lockstep=False, spin_s=5e-4) == pytest.approx(1e-4)
    assert loop_spin_s(1e-3, lockstep=True, spin_s=5e-3) == 5e-3  # lockstep has no period
    assert loop_spin_s(paper.t_s_s, lockstep=True, spin_s=0.0) == 0.0


def test_the_loop_refuses_a_spin_of_a_period_or_more(paper):
    from rigctl.runtime.loop import ControlLoop

    clock = StepClock()
    with pytest.raises(ValueError, match="spin"):
        ControlLoop(RigInterface(SilentBus(clock), clock=clock), paper, spin_s=paper.t_s_s)
    with pytest.raises(ValueError, match="spin"):  # lockstep: no period, a bound of its own
        ControlLoop(RigInterface(SilentBus(clock), clock=clock), paper, lockstep=True,
                    spin_s=0.011)  # fmt: skip


LOCKED_THREAD = """
import resource, sys, threading
from rigctl.runtime.loop import realtime_setup
print(realtime_setup())
def rss_mib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
before = rss_mib()
threading.stack_size(256 << 20)
t = threading.Thread(target=lambda: None)
t.start(); t.join()
print(rss_mib() - before)
"""


def test_memory_is_locked_on_fault_not_populated():
    """A thread with a 256 MiB stack, started after the real-time setup, adds only the
    pages it touches (MCL_FUTURE without MCL_ONFAULT would make all of it resident)."""
    out = subprocess.run([sys.executable, "-c", LOCKED_THREAD], capture_output=True, text=True,
                         check=True)  # fmt: skip
    setup, grown_mib = out.stdout.splitlines()
    assert "mlockall on fault" in setup, setup
    assert float(grown_mib) < 32.0


HOLD_LATENCY = """
import sys
from rigctl.runtime.loop import realtime_setup
print(realtime_setup(), flush=True)
sys.stdin.readline()
"""


def current_latency_target_us():
    fd = os.open("/dev/cpu_dma_latency", os.O_RDONLY)
    try:
        return int.from_bytes(os.read(fd, 4), sys.byteorder)
    finally:
        os.close(fd)


def test_the_loop_holds_a_wake_up_latency_of_0_us_while_it_lives():
    """PM QoS: while a real-time process lives every CPU is asked to wake within 0 µs (idle
    CPUs poll instead of halting, which a VM's host wakes late); its end withdraws it.
    (Another process may hold the same request: this one's is told by its open file.)"""
    before = current_latency_target_us()
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LATENCY], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert "wake-up latency 0 µs" in proc.stdout.readline()
        assert current_latency_target_us() == 0
        fds = Path(f"/proc/{proc.pid}/fd")
        assert "/dev/cpu_dma_latency" in {os.readlink(fd) for fd in fds.iterdir()}
    finally:
        proc.communicate("\n", timeout=30)
    assert current_latency_target_us() == before


def test_floor_loop_keeps_its_schedule():
    """In a process of its own, as the bench runs it (it changes its policy and CPU)."""
    code = "import json; from rigctl import bench; print(json.dumps(bench.floor_loop(0.5, 0.05, 5e-4)))"
    r = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                  check=True).stdout)  # fmt: skip
    assert r["ticks"] == 10
    assert 0.0 <= r["lateness_p50_ms"] <= r["lateness_p99_ms"] <= r["lateness_max_ms"]


def test_options_name_what_is_wrong():
    for argv, why in [(["--rates", "20,0"], "expected rates in Hz"),
                      (["--skip", "compute,nap"], "unknown step 'nap'"),
                      (["--lateness-s", "-1"], "expected seconds")]:  # fmt: skip
        out = rigctl(["bench", *argv])
        assert out.returncode == 2 and why in out.stderr, out.stderr


@pytest.mark.slow
def test_bench_measures_sim_and_lockstep_and_writes_json(tmp_path):
    """The steps that need no minutes of real time, as a user runs them."""
    report = tmp_path / "bench.json"
    skip = ",".join(step for step in bench.STEPS if step not in ("sim", "lockstep"))
    out = rigctl(["bench", "--skip", skip, "--json", str(report)], timeout_s=600)
    assert out.returncode == 0, out.stderr
    results = json.loads(report.read_text())
    assert results.keys() == {"machine", "sim", "lockstep"}  # every other step skipped
    assert results["lockstep"]["exit_code"] == 0
    for step in ("sim", "lockstep"):
        assert results[step]["x_real_time"] > 1.0
    assert results["machine"]["cpus"] >= 1
    assert "lockstep over the bus" in out.stdout and "rigctl sim" in out.stdout


def test_bench_campaign_times_every_controller_on_one_worker(tmp_path):
    from rigctl.control.registry import CONTROLLERS

    path = bench.scenario_file(tmp_path, "short", 2.5, 0.05)
    out = bench.bench_campaign(path, samples=3, one_by_one=2)
    assert out["workers"] == 1 and out["runs"] == 3 * len(CONTROLLERS) and out["failed"] == 0
    assert out["simulated_s"] == pytest.approx(3 * len(CONTROLLERS) * 2.5)
    alone = out["one_by_one"]
    assert alone["runs"] == 2 * len(CONTROLLERS) and alone["failed"] == 0
    for r in (out, alone):
        assert r["simulated_s_per_wall_s_per_core"] == pytest.approx(r["simulated_s"] / r["wall_s"])
    assert out["batched_over_one_by_one"] == pytest.approx(
        out["simulated_s_per_wall_s_per_core"] / alone["simulated_s_per_wall_s_per_core"]
    )
    assert "rigctl campaign on one worker" in bench.table({"campaign": out})


BUSY_FROM_A_REAL_TIME_CALLER = """
import json, os, subprocess, time
from rigctl import bench
os.sched_setaffinity(0, {0})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
started = []
real_popen = subprocess.Popen
subprocess.Popen = lambda *a, **k: started.append(real_popen(*a, **k)) or started[-1]
with bench.busy_core():
    time.sleep(0.5)
    child = started[0].pid
    stat = open(f"/proc/{child}/stat").read().rsplit(")", 1)[1].split()
    during = {"policy": os.sched_getscheduler(child), "cpus": sorted(os.sched_getaffinity(child)),
              "user_ticks": int(stat[11])}
print(json.dumps(during | {"stopped_after": started[0].poll() is not None}))
"""


def test_the_busy_core_spins_at_the_normal_policy_while_the_block_runs():
    """Even from a SCHED_FIFO caller pinned to CPU 0 (as the bench's floor loop is): a
    real-time spinner would starve that CPU, and this test would time out."""
    out = run([sys.executable, "-c", BUSY_FROM_A_REAL_TIME_CALLER], 60)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout)
    assert seen["policy"] == os.SCHED_OTHER
    assert seen["cpus"] == [os.cpu_count() - 1]
    assert seen["user_ticks"] > 0  # it did spin
    assert seen["stopped_after"]  # and stopped with the block


ORPHANED = """
import subprocess, time
from rigctl import bench
started = []
real_popen = subprocess.Popen
subprocess.Popen = lambda *a, **k: started.append(real_popen(*a, **k)) or started[-1]
with bench.busy_core():
    print(started[0].pid, flush=True)
    time.sleep(60)
"""


def test_the_busy_core_dies_with_the_process_that_started_it():
    """A bench or flake-check killed mid-run (SIGKILL: no clean-up runs) leaves no spinner."""
    parent = subprocess.Popen([sys.executable, "-c", ORPHANED], stdout=subprocess.PIPE, text=True)
    spinner = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    for _ in range(100):  # the kernel's SIGTERM to it, then init reaps it
        try:
            os.kill(spinner, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(spinner, 9)
    pytest.fail(f"the busy process {spinner} outlived its parent")
