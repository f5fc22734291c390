"""The command lines run in this process, watched: every frame on their virtual bus channel
(a python-can listener on it), every bus opened, real-time setup and process start.

``rigctl run`` and ``virtual-rig`` are given ``--bus virtual:<channel>``; the listener
joins that channel before the command starts. Real-time setup (SCHED_FIFO, mlockall)
and process starts are recorded, not done: the test process keeps its scheduling."""

from __future__ import annotations

import contextlib
import io
import itertools
import os
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from unittest import mock

import can

import drivers.bus
from rigctl.cli import main as rigctl_main
from rigctl.params import Scenario
from virtual_rig.cli import main as rig_main
from virtual_rig.nodes import VirtualRig

_channels = itertools.count()


@dataclass
class Watched:
    code: int
    stdout: str
    stderr: str
    frames: list[can.Message] = field(default_factory=list)
    buses_opened: list[str] = field(default_factory=list)
    realtime_setups: int = 0
    processes: list[list[str]] = field(default_factory=list)

    @property
    def started_nothing(self) -> bool:
        """No bus opened, no frame sent, no real-time setup, no process."""
        return not (self.frames or self.buses_opened or self.realtime_setups or self.processes)

    def problems(self) -> list[str]:
        return self.stderr.splitlines()


def new_channel() -> str:
    return f"rigctl-cli-probe-{next(_channels)}"


@contextlib.contextmanager
def _watching(watched: Watched) -> Iterator[None]:
    real_open = drivers.bus.open_bus

    def open_bus(spec):
        watched.buses_opened.append(str(spec))
        return real_open(spec)

    def realtime_setup(*_args, **_kwargs):
        watched.realtime_setups += 1
        return "real-time: none (test)"

    real_popen = subprocess.Popen

    def start(argv, *args, **kwargs):
        if list(argv)[:1] in (["git"], ["uname"]):  # a recording's provenance: the
            return real_popen(argv, *args, **kwargs)  # revision and the machine it ran on
        watched.processes.append(list(argv))
        raise RuntimeError("a process would have started")

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch("drivers.bus.open_bus", open_bus))
        stack.enter_context(mock.patch("virtual_rig.cli.open_bus", open_bus))
        stack.enter_context(mock.patch("rigctl.runtime.loop.realtime_setup", realtime_setup))
        stack.enter_context(mock.patch.object(subprocess, "Popen", start))
        stack.enter_context(mock.patch.object(subprocess, "call", start))
        try:
            yield
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)


Rig = tuple[threading.Thread, threading.Event]


def lockstep_rig(scenario: Scenario, channel: str) -> Rig:
    """A lockstep virtual rig of ``scenario`` on virtual bus ``channel``, for ``rig=``."""
    bus = can.Bus(interface="virtual", channel=channel)
    rig, stop = VirtualRig(bus, scenario), threading.Event()

    def run() -> None:
        try:
            rig.run_lockstep(stop=stop.is_set, start_timeout_s=30.0)
        finally:
            bus.shutdown()

    return threading.Thread(target=run, daemon=True), stop


@contextlib.contextmanager
def _scheduling_kept() -> Iterator[None]:
    """The calling thread's scheduling as before the block: a command run in real time
    (virtual-rig, rigctl run) takes SCHED_FIFO and a CPU for its process, which here is
    the test run's; left so, its main thread would starve every later test's threads
    (and threads it starts, BLAS's spinning workers among them, inherit the policy)."""
    policy, param, cpus = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)
        os.sched_setaffinity(0, cpus)


def watch(command: Callable[[list[str]], int], argv: list[str], channel: str,
          rig: Rig | None = None) -> Watched:  # fmt: skip
    """Run ``command(argv)`` (rigctl.cli.main or virtual_rig.cli.main) with stdout and stderr
    captured and a listener on virtual bus ``channel``; ``rig`` (a thread on that channel,
    and the event that stops it) is started just before, stopped and joined after. An
    argparse refusal (SystemExit) is its code."""
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    out, err = io.StringIO(), io.StringIO()
    watched = Watched(0, "", "")
    try:
        with (_watching(watched), _scheduling_kept(), contextlib.redirect_stdout(out),
              contextlib.redirect_stderr(err)):  # fmt: skip
            if rig is not None:
                rig[0].start()
            try:
                watched.code = command(argv)
            except SystemExit as exc:
                watched.code = int(exc.code or 0)
        if rig is not None:
            rig[1].set()  # a controller that stopped early leaves the lockstep rig waiting
            rig[0].join(10)
        while (msg := listener.recv(timeout=0)) is not None:
            watched.frames.append(msg)
    finally:
        listener.shutdown()
    watched.stdout, watched.stderr = out.getvalue(), err.getvalue()
    return watched


def rigctl(argv: list[str], channel: str | None = None, **kw) -> Watched:
    return watch(rigctl_main, argv, channel or new_channel(), **kw)


def virtual_rig(argv: list[str], channel: str | None = None, **kw) -> Watched:
    return watch(rig_main, argv, channel or new_channel(), **kw)
