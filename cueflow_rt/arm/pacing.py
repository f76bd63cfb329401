"""Deadline pacing on a monotonic clock, and the stop signals of a control loop."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from types import FrameType

__all__ = ["deadlines", "install_stop_signals"]


def deadlines(
    clock: Callable[[], float],
    period_s: float,
    on_overrun: Callable[[int], None],
    sleep: Callable[[float], None] = time.sleep,
) -> Iterator[int]:
    """Yield once per period, on deadlines ``t0 + k * period``. A late iteration skips the
    deadlines it missed (reported to ``on_overrun`` with their count) instead of bursting
    through them to catch up: a burst would send several ticks of motion back to back."""
    next_t = clock()
    k = 0
    while True:
        now = clock()
        if now < next_t:
            sleep(next_t - now)
        yield k
        k += 1
        next_t += period_s
        late = clock() - next_t
        if late > period_s:
            skipped = int(late // period_s)
            on_overrun(skipped)
            next_t += skipped * period_s


def install_stop_signals(on_signal: Callable[[int], None]) -> Callable[[], None] | None:
    """Route SIGINT and SIGTERM to ``on_signal`` (no KeyboardInterrupt mid-tick); return a
    function that puts the previous handlers back. None off the main thread, where Python
    cannot install handlers."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: FrameType | None) -> None:
        on_signal(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore
