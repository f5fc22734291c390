"""The runtime against the virtual rig in one process: python-can's virtual bus, the rig
in a thread, and an independent listener on the same channel."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import threading
from collections.abc import Iterator

import can

from drivers.profile import RoleCodec
from rigctl.runtime.loop import ControlLoop
from rigctl.runtime.rig_io import RigInterface
from virtual_rig.nodes import VirtualRig

_channels = itertools.count()
RIG_PRIORITY, LOOP_PRIORITY = 45, 50  # as virtual-rig and rigctl run take them


@contextlib.contextmanager
def realtime_thread(priority: int) -> Iterator[None]:
    """The calling thread at SCHED_FIFO ``priority`` for the block, where permitted (Linux
    schedules threads, not processes): the rig thread stands for hardware and the loop for
    the real-time process, so neither waits behind the machine's other work, as in a run."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        yield
        return
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def run_over_virtual_bus(
    scenario, sink=None, *, lockstep, faults=(), rig_stops_after_s=None, wait_rearm=False,
    rearm=None, rig_hook=None, rig_timeout_s=10.0, rig_starts=((0.0, None),), stop=None,
    loop_hook=None, profile=None, controller=None, dp_abort_pa=math.inf,
):  # fmt: skip
    """Run ``scenario`` through ControlLoop (telemetry to ``sink``, which the caller closes)
    against a VirtualRig with ``faults``; ``rig_hook(rig)`` may wrap the rig before it
    starts, ``loop_hook(loop)`` the loop; the real-time rig stops after
    ``rig_stops_after_s``. ``rig_starts`` lists (delay after the previous start ended, run
    time or None) for a rig started late or restarted: a new rig process each time. With
    ``rearm`` the loop waits in a safe stop for it; ``stop`` is the loop's stop request.
    Both speak ``profile`` (drivers.profile; the shipped layout if None). ``controller``
    and ``dp_abort_pa`` go to the loop (a jog's). Returns loop, the last rig, outcome, and
    every frame the listener saw."""

    def codec():
        return None if profile is None else RoleCodec(profile)

    channel = f"rigctl-test-{next(_channels)}"
    ctl_bus, spy = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    done = threading.Event()
    rigs: list[VirtualRig] = []

    def new_rig() -> VirtualRig:
        rig = VirtualRig(can.Bus(interface="virtual", channel=channel), scenario, codec(),
                         faults=tuple(faults))  # fmt: skip
        if rig_hook is not None:
            rig_hook(rig)
        rigs.append(rig)
        return rig

    def rig_life() -> None:
        with realtime_thread(RIG_PRIORITY):
            rig_runs()

    def rig_runs() -> None:
        for delay_s, run_s in rig_starts:
            if done.wait(delay_s):
                return
            rig = new_rig()
            if lockstep:
                rig.run_lockstep(stop=done.is_set)
            else:
                duration = run_s if run_s is not None else rig_stops_after_s
                rig.run_realtime(duration, stop=done.is_set)
            rig.bus.shutdown()

    thread = threading.Thread(target=rig_life, daemon=True)
    thread.start()
    loop = ControlLoop(RigInterface(ctl_bus, codec()), scenario, sink=sink, lockstep=lockstep,
                       wait_rearm=wait_rearm or rearm is not None,
                       rig_timeout_s=rig_timeout_s, controller=controller,
                       dp_abort_pa=dp_abort_pa)  # fmt: skip
    if loop_hook is not None:
        loop_hook(loop)
    with realtime_thread(LOOP_PRIORITY):
        outcome = loop.run(stop=stop or (lambda: False), rearm=rearm or (lambda: False))
    done.set()
    thread.join(5)
    frames = []
    while (msg := spy.recv(timeout=0)) is not None:
        frames.append(msg)
    for bus in (ctl_bus, spy):
        bus.shutdown()
    return loop, (rigs[-1] if rigs else None), outcome, frames
