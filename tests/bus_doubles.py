"""Test doubles for the arm's CAN bus (test support, not shipped in the package).

``FaultInjectingBus`` wraps a bus and fails sends on request; ``BusRecorder`` records every frame
on a bus, as ``candump`` does. Both run on python-can's real buses (``virtual``, ``vcan0``).
"""

from __future__ import annotations

import errno
import threading
import time
from collections.abc import Callable

import can


class FaultInjectingBus(can.BusABC):
    """A python-can bus that forwards to ``inner`` and fails sends on request.

    For tests and drills of the send path: ``fail_sends(n)`` makes the next ``n`` sends raise
    as a real interface does (``CanOperationError``; ``buffer_full=True`` gives ENOBUFS, the
    SocketCAN error of a full transmit queue), ``bus_off()`` makes the bus report
    ``BusState.ERROR`` and every send fail with ENETDOWN until ``recover()`` (as the kernel's
    ``restart-ms`` would bring it back). Receiving is never affected.
    """

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self._fail_remaining = 0
        self._fail_errno = errno.EIO
        self._bus_off = False
        self.sent = 0
        self.failed = 0
        super().__init__(channel=getattr(inner, "channel_info", "wrapped"))
        self.channel_info = f"fault-injecting({inner.channel_info})"

    # --- what a test asks for -----------------------------------------------------------------

    def fail_sends(self, n: int, *, buffer_full: bool = False) -> None:
        self._fail_remaining = n
        self._fail_errno = errno.ENOBUFS if buffer_full else errno.EIO

    def bus_off(self) -> None:
        self._bus_off = True

    def recover(self) -> None:
        self._bus_off = False
        self._fail_remaining = 0

    # --- python-can's bus interface -------------------------------------------------------------

    @property
    def state(self) -> can.BusState:
        return can.BusState.ERROR if self._bus_off else self.inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.inner.state = new_state

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._bus_off:
            self.failed += 1
            raise can.CanOperationError("Failed to transmit: bus-off", errno.ENETDOWN)
        if self._fail_remaining > 0:
            self._fail_remaining -= 1
            self.failed += 1
            reason = "No buffer space available" if self._fail_errno == errno.ENOBUFS else "I/O"
            raise can.CanOperationError(f"Failed to transmit: {reason}", self._fail_errno)
        self.inner.send(msg, timeout)
        self.sent += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class BusRecorder:
    """Records every frame seen on a bus from its own thread (a sniffer, like ``candump``).

    ``frames()`` returns ``(receive time, can_id, data)`` in arrival order; ``clear()`` starts
    over. Tests assert on what reached the bus through it; it is also a debugging aid.
    """

    def __init__(self, bus: can.BusABC, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self._clock = clock
        self._lock = threading.Lock()
        self._frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.02)
            if msg is None or msg.is_error_frame or msg.is_extended_id:
                continue
            with self._lock:
                self._frames.append((self._clock(), msg.arbitration_id, bytes(msg.data)))

    def frames(self) -> list[tuple[float, int, bytes]]:
        with self._lock:
            return list(self._frames)

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()
