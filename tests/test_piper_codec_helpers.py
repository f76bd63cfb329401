"""python-can glue of cueflow_rt.arm.codec."""

from __future__ import annotations

import pytest

from cueflow_rt.arm import codec

can = pytest.importorskip("can")


def test_messages_round_trip_through_a_virtual_bus() -> None:
    frames = codec.encode_joint_command([0.1, 0.2, -0.3, 0.4, -0.5, 0.6], gripper_m=0.03)
    channel = "cueflow_codec_helpers"
    with (
        can.Bus(channel=channel, interface="virtual") as tx,
        can.Bus(channel=channel, interface="virtual") as rx,
    ):
        for msg in codec.to_messages(frames):
            assert msg.is_extended_id is False
            tx.send(msg)
        got = []
        for _ in frames:
            msg = rx.recv(1.0)
            assert msg is not None
            decoded = codec.decode_message(msg)
            assert isinstance(decoded, codec.Frame)
            got.append((decoded.can_id, decoded.encode()))
    assert got == frames


def test_extended_remote_and_error_frames_are_not_ours() -> None:
    ext = can.Message(arbitration_id=0x2A5, data=bytes(8))  # python-can's default: extended
    assert codec.decode_message(ext) == codec.NotOurs(0x2A5)
    remote = can.Message(arbitration_id=0x2A5, is_extended_id=False, is_remote_frame=True)
    assert isinstance(codec.decode_message(remote), codec.NotOurs)
    std = can.Message(arbitration_id=0x2A5, data=bytes(8), is_extended_id=False)
    assert isinstance(codec.decode_message(std), codec.Frame)
