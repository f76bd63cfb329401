"""Real-time scheduling for the bridge's process, where the system allows it.

Under the default scheduler a 200 Hz Python loop shares the CPU fairly with everything else: a
process it wakes (the emulator on the same machine, a CAN daemon) or a busy neighbour (the
policy server) can preempt it mid-tick, which shows up as send calls that take 100+ us and as
period jitter of several ms. SCHED_FIFO keeps the tick running until it sleeps. It needs root or
CAP_SYS_NICE (or an rtprio limit in /etc/security/limits.conf); without it the bridge still runs,
and this says why it is not real-time.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Iterator

__all__ = ["TICK_GIL_SWITCH_S", "lock_memory", "short_gil_switch", "use_fifo_scheduling"]

# While the tick runs, another Python thread of the process holds the GIL this long at most
# before it must hand it over (the interpreter's default is 5 ms).
TICK_GIL_SWITCH_S = 0.0005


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


class _SwitchInterval:
    """Who holds the interpreter's switch interval short: a count, so that the first tick loop
    to end does not put the default back under another that is still running."""

    lock = threading.Lock()
    holders = 0
    previous = 0.0


@contextlib.contextmanager
def short_gil_switch(interval_s: float = TICK_GIL_SWITCH_S) -> Iterator[None]:
    """The interpreter's thread switch interval at most ``interval_s`` inside the block.

    SCHED_FIFO decides who gets a core, not who gets the GIL. Each send and receive of the tick
    is a system call that lets the GIL go; a busy thread of the same process (the producer
    rendering, packing or decoding an observation) takes it, and the tick then waits up to one
    switch interval to get it back, once per call. Beside a pure-Python loop, a drain of 20-40
    frames took up to about 200 ms with the default 5 ms, and under 5 ms with 0.5 ms
    (``scripts/gil_convoy_probe.py``; ``docs/bench.md``). A C call that keeps the GIL
    still blocks the tick for as long as it runs; no interval helps there. The setting is the
    process's: blocks in several threads share it, and the last to end restores it.
    """
    state = _SwitchInterval
    with state.lock:
        if state.holders == 0:
            state.previous = sys.getswitchinterval()
        state.holders += 1
        sys.setswitchinterval(min(sys.getswitchinterval(), interval_s))
    try:
        yield
    finally:
        with state.lock:
            state.holders -= 1
            if state.holders == 0:
                sys.setswitchinterval(state.previous)
