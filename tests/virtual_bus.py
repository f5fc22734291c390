"""The runtime against the virtual rig in one process: python-can's virtual bus, the rig
in a thread, and an independent listener on the same channel."""

from __future__ import annotations

import itertools
import threading

import can

from rigctl.runtime.loop import ControlLoop
from rigctl.runtime.rig_io import RigInterface
from virtual_rig.nodes import VirtualRig

_channels = itertools.count()


def run_over_virtual_bus(
    scenario, sink=None, *, lockstep, faults=(), rig_stops_after_s=None, wait_rearm=False,
    rearm=None, rig_hook=None,
):  # fmt: skip
    """Run ``scenario`` through ControlLoop (telemetry to ``sink``, which the caller closes)
    against a VirtualRig with ``faults``; ``rig_hook(rig)`` may wrap the rig before it
    starts; the real-time rig stops after ``rig_stops_after_s``; with ``rearm`` the loop
    waits in a safe stop for it. Returns loop, rig, outcome, and every frame the listener
    saw."""
    channel = f"rigctl-test-{next(_channels)}"
    rig_bus, ctl_bus, spy = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    rig = VirtualRig(rig_bus, scenario, faults=tuple(faults))
    if rig_hook is not None:
        rig_hook(rig)
    stop = threading.Event()
    if lockstep:
        target, kwargs = rig.run_lockstep, {"stop": stop.is_set}
    else:
        target, kwargs = rig.run_realtime, {"duration_s": rig_stops_after_s, "stop": stop.is_set}
    thread = threading.Thread(target=target, kwargs=kwargs, daemon=True)
    thread.start()
    loop = ControlLoop(RigInterface(ctl_bus, sink=sink), scenario, lockstep=lockstep,
                       wait_rearm=wait_rearm or rearm is not None)  # fmt: skip
    outcome = loop.run(rearm=rearm or (lambda: False))
    stop.set()
    thread.join(5)
    frames = []
    while (msg := spy.recv(timeout=0)) is not None:
        frames.append(msg)
    for bus in (rig_bus, ctl_bus, spy):
        bus.shutdown()
    return loop, rig, outcome, frames
