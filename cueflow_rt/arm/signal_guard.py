"""SIGINT and SIGTERM for the whole life of an arm bridge, not only inside its ``run()``.

A stop signal that finds no handler of the bridge's would interrupt it anywhere (a
KeyboardInterrupt in the middle of an activation) or end the process at once (SIGTERM), and
leave an enabled arm holding its last target with nobody commanding it. :class:`SignalGuard`
routes both signals to the bridge from its first lifecycle call until ``close()``; the bridge
makes the arm safe, then calls :meth:`SignalGuard.pass_on`: the signal does what it would have
done without the bridge.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

__all__ = ["SignalGuard"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_Handler = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None


class SignalGuard:
    """Routes SIGINT and SIGTERM to ``on_signal(signum)`` between ``install`` and ``restore``."""

    def __init__(self, on_signal: Callable[[int], None]) -> None:
        self._on_signal = on_signal
        self._previous: dict[int, _Handler] = {}
        self._handler = self._handle  # one bound method: restore() compares against it
        self.active = False

    def install(self) -> None:
        """Idempotent. Only on the main thread: Python runs signal handlers there alone, and
        ``signal.signal`` raises anywhere else (the bridge then handles signals in ``run()``
        only, as before)."""
        if self.active or threading.current_thread() is not threading.main_thread():
            return
        self._previous = {sig: signal.signal(sig, self._handler) for sig in STOP_SIGNALS}
        self.active = True

    def restore(self) -> None:
        """Put the previous handlers back, where ours is still the one installed: a handler
        installed after ours (chaining to it or not) stays. Idempotent."""
        if not self.active:
            return
        self.active = False  # from now on our handler, wherever it still is, passes signals on
        if threading.current_thread() is not threading.main_thread():
            return  # signal.signal would raise: left in place, inactive
        for sig, previous in self._previous.items():
            if signal.getsignal(sig) is self._handler:
                signal.signal(sig, previous)

    def pass_on(self, signum: int) -> None:
        """Do what the signal would have done without the bridge: call the previous handler
        (Python's own SIGINT handler raises KeyboardInterrupt), nothing if it was ignored, and
        for the default action (SIGTERM's: the process ends) raise SystemExit(128 + signum),
        the exit status a shell reports for it, unwinding so ``finally`` blocks and
        ``__exit__`` (which closes the bus) still run."""
        previous = self._previous.get(signum, signal.SIG_DFL)
        if callable(previous):
            previous(signum, None)
        elif previous != signal.SIG_IGN:  # SIG_DFL, or a handler not installed from Python
            raise SystemExit(128 + signum)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.active:
            self._on_signal(signum)
        else:  # restored, but still behind a handler installed after ours
            self.pass_on(signum)
