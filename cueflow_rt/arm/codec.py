"""The PiPER CAN codec for Python callers: the Rust codec's names, plus python-can glue.

Everything here is re-exported from :mod:`cueflow_rt._rust` except two helpers that bridge to
python-can. Two python-can facts they handle: ``can.Message`` defaults to an *extended* ID
(the arm uses standard 11-bit IDs), and ``Message.data`` is a ``bytearray``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from cueflow_rt._rust import (
    ArmState,
    ArmStateAggregator,
    FirmwareVersion,
    Frame,
    NotOurs,
    Protocol,
    Reading,
    decode_frame,
    encode_frame,
    encode_joint_command,
    encode_joint_command_into,
)

__all__ = [
    "ArmState",
    "ArmStateAggregator",
    "FirmwareVersion",
    "Frame",
    "NotOurs",
    "Protocol",
    "Reading",
    "decode_frame",
    "decode_message",
    "encode_frame",
    "encode_joint_command",
    "encode_joint_command_into",
    "to_messages",
]


def to_messages(frames: Iterable[tuple[int, bytes]]) -> list[Any]:
    """``[(can_id, data), ...]`` (e.g. from :func:`encode_joint_command`) as standard-ID
    ``can.Message`` objects, ready for ``bus.send``."""
    import can  # python-can (the robot extra): the codec itself needs only the core install

    return [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]


def decode_message(message: Any, protocol: Protocol = Protocol.V2) -> Frame | NotOurs:
    """Decode a received ``can.Message``. Extended-ID, remote and error frames are never PiPER
    frames: they come back as :class:`NotOurs` like any other traffic we do not decode."""
    can_id = int(message.arbitration_id)
    if message.is_extended_id or message.is_remote_frame or message.is_error_frame:
        return NotOurs(can_id)
    return decode_frame(can_id, bytes(message.data), protocol)
