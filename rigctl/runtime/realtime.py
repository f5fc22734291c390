"""Process-wide real-time requests that the controller and the virtual rig share."""

from __future__ import annotations

import os
import sys

# In lockstep each side waits for the other's frames, about a millisecond a tick here: for
# this long after a frame each polls the bus without sleeping. A vCPU that halts in the wait
# resumes slower; both spinning took the paper scenario's lockstep from a median of 41 to
# 56x real time in ten alternated runs (session 18, README "Speed and footprint").
LOCKSTEP_SPIN_S = 2e-3
# a longer lockstep spin only burns CPU: the other side answers within a few ms or is stuck
MAX_LOCKSTEP_SPIN_S = 0.01

_LATENCY_REQUESTS: list[int] = []  # open PM QoS requests: closing one withdraws it


def hold_wakeup_latency() -> str | None:
    """Ask every CPU for a wake-up latency of 0 µs while this process lives (PM QoS,
    /dev/cpu_dma_latency): where the kernel has a cpuidle driver, an idle CPU then polls
    instead of halting. On a VM the host wakes a halted vCPU, the likeliest reason why an
    idle SCHED_FIFO sleeper here woke 46 ms late once in 15 min with no steal time counted.
    Without a driver (/sys/devices/system/cpu/cpuidle/current_driver "none", as on the VM
    of session 18) idle CPUs halt whatever is asked. None if done, else why not."""
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        return f"cpu_dma_latency ({exc.strerror})"
    try:
        os.write(fd, (0).to_bytes(4, sys.byteorder))
    except OSError as exc:
        os.close(fd)
        return f"cpu_dma_latency ({exc.strerror})"
    _LATENCY_REQUESTS.append(fd)
    return None
