"""Real-time scheduling for the bridge's process, where the system allows it.

Under the default scheduler a 200 Hz Python loop shares the CPU fairly with everything else: a
process it wakes (the emulator on the same machine, a CAN daemon) or a busy neighbour (the
policy server) can preempt it mid-tick, which shows up as send calls that take 100+ us and as
period jitter of several ms. SCHED_FIFO keeps the tick running until it sleeps. It needs root or
CAP_SYS_NICE (or an rtprio limit in /etc/security/limits.conf); without it the bridge still runs,
and this says why it is not real-time.
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["lock_memory", "use_fifo_scheduling"]


def use_fifo_scheduling(priority: int = 50) -> str:
    """Put the calling thread under SCHED_FIFO at ``priority``; return what happened."""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (this platform has no sched_setscheduler)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return "SCHED_OTHER (no permission for SCHED_FIFO: needs CAP_SYS_NICE or an rtprio limit)"
    except OSError as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    return f"SCHED_FIFO priority {priority}"


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page of this process is reclaimed and faulted
    back in mid-tick (ros2_control's ``lock_memory``); return what happened."""
    if sys.platform != "linux":
        return "memory not locked (Linux only)"
    libc = ctypes.CDLL(None, use_errno=True)
    mcl_current, mcl_future = 1, 2
    if libc.mlockall(mcl_current | mcl_future) != 0:
        err = ctypes.get_errno()
        return f"memory not locked ({os.strerror(err)}: needs CAP_IPC_LOCK or a memlock limit)"
    return "memory locked"
