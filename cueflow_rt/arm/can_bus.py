"""python-can glue for the arm side: opening a bus safely, classifying send failures, and a
fault-injecting bus wrapper for tests of the bridge's send path.

Two facts shape this module. On ``udp_multicast`` (the cross-process bus used where the kernel
has no CAN) frames are IP packets, so :func:`open_bus` only accepts an IPv4 multicast group and
sets the TTL to 0: a frame never leaves the host (run it inside a private network namespace that
holds only ``lo``, see docs/arm.md). And python-can reports every send failure as a
``CanOperationError``; the bridge needs to tell a transient failure (a full transmit queue, a
lost arbitration) from a bus that is gone (bus-off, the interface down), because the two get
different fault reactions.
"""

from __future__ import annotations

import enum
import errno
import ipaddress
import threading
import time
from collections.abc import Callable
from typing import Any

import can

__all__ = [
    "CAN_ERR_BUSOFF",
    "BusRecorder",
    "FaultInjectingBus",
    "SendFailure",
    "classify_send_error",
    "is_bus_off",
    "open_bus",
]

# SocketCAN error-frame class bit for bus-off (linux/can/error.h), in the error frame's ID.
CAN_ERR_BUSOFF = 0x40
# The IPv4 group our docs and tests use for udp_multicast (python-can's default is an IPv6 group
# that never delivers on lo).
DEFAULT_MULTICAST_GROUP = "239.74.163.2"


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """Open a python-can bus for the arm. ``udp_multicast`` is restricted to the local host."""
    if interface == "udp_multicast":
        try:
            group = ipaddress.ip_address(channel)
        except ValueError:
            raise ValueError(
                f"udp_multicast channel {channel!r}: expected an IPv4 multicast group such as "
                f"{DEFAULT_MULTICAST_GROUP}"
            ) from None
        if group.version != 4 or not group.is_multicast:
            raise ValueError(f"udp_multicast channel {channel!r}: not an IPv4 multicast group")
        kwargs.setdefault("hop_limit", 0)  # TTL 0: delivered on this host only
        if kwargs["hop_limit"] != 0:
            raise ValueError("udp_multicast: hop_limit must be 0 (frames stay on this host)")
    return can.Bus(interface=interface, channel=channel, **kwargs)


class SendFailure(enum.Enum):
    """Why a frame could not be sent, as far as the bridge's fault reactions care."""

    TRANSIENT = "transient"  # buffer full, a timeout, a lost arbitration: try again next tick
    BUS_OFF = "bus_off"  # the controller left the bus or the interface is down


_BUS_GONE_ERRNOS = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF, errno.ENETUNREACH}


def is_bus_off(bus: can.BusABC) -> bool:
    """The bus reports it is off (python-can's ``BusState.ERROR``)."""
    try:
        return bool(bus.state is can.BusState.ERROR)
    except (NotImplementedError, can.CanError, OSError):
        return False


def classify_send_error(exc: BaseException, bus: can.BusABC) -> SendFailure:
    """Sort a send exception into the bridge's two tiers (see the module docstring)."""
    if is_bus_off(bus):
        return SendFailure.BUS_OFF
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    cause = exc.__cause__ or exc.__context__
    if code is None and isinstance(cause, OSError):
        code = cause.errno
    if code in _BUS_GONE_ERRNOS:
        return SendFailure.BUS_OFF
    return SendFailure.TRANSIENT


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
