"""Process-wide real-time requests that the controller and the virtual rig share."""

from __future__ import annotations

import os
import sys

_LATENCY_REQUESTS: list[int] = []  # open PM QoS requests: closing one withdraws it


def hold_wakeup_latency() -> str | None:
    """Ask every CPU for a wake-up latency of 0 µs while this process lives (PM QoS,
    /dev/cpu_dma_latency): an idle CPU then polls instead of halting. On a VM the host
    wakes a halted vCPU, the likeliest reason why an idle SCHED_FIFO sleeper here woke
    46 ms late once in 15 min with no steal time counted. None if done, else why not."""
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
