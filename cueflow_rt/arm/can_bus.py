"""python-can glue for the arm side: opening a bus safely and classifying send failures.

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
from typing import Any

import can

__all__ = [
    "CAN_ERR_BUSOFF",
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
