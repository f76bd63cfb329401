"""Our codec against piper-sdk 0.6.2's full interface on a python-can virtual bus.

The SDK sends commands and a sniffer captures them (our encoder must produce the same frames);
the sniffer then plays the arm with feedback frames from *our* encoder, and the SDK's read
thread must decode the values we meant. The SDK leaks its threads and keeps one instance per
channel name, so every test uses a fresh channel.
"""

from __future__ import annotations

import math
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest

from cueflow_rt import _rust as r

can = pytest.importorskip("can")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    sdk = pytest.importorskip("piper_sdk")

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

K_ANGLE = 180000.0 / math.pi


@pytest.fixture
def bus_pair() -> Iterator[tuple[Any, Any]]:
    name = f"piper_{uuid.uuid4().hex[:12]}"
    piper = sdk.C_PiperInterface_V2(can_name=name, judge_flag=False, can_auto_init=False)
    piper.CreateCanBus(name, bustype="virtual", expected_bitrate=1000000, judge_flag=False)
    sniff = can.Bus(channel=name, interface="virtual")
    piper.ConnectPort(piper_init=False)
    try:
        yield piper, sniff
    finally:
        sniff.shutdown()
        piper.DisconnectPort()


def captured(sniff: Any, n: int) -> list[tuple[int, bytes]]:
    frames = []
    for _ in range(n):
        msg = sniff.recv(1.0)
        assert msg is not None, "the SDK sent fewer frames than expected"
        frames.append((msg.arbitration_id, bytes(msg.data)))
    return frames


def wait_for(check: Callable[[], bool], timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.005)
    raise AssertionError("the SDK did not decode the frame in time")


def test_sdk_commands_equal_ours(bus_pair: tuple[Any, Any]) -> None:
    piper, sniff = bus_pair
    ints = [10000, 20000, -30000, 0, 45000, -90000]
    piper.MotionCtrl_2(0x01, 0x01, 50, 0x00)
    piper.JointCtrl(*ints)
    piper.GripperCtrl(50000, 1000, 0x01, 0)
    sdk_frames = captured(sniff, 5)
    ours = r.encode_joint_command(
        [i / K_ANGLE for i in ints], gripper_m=0.05, gripper_effort_nm=1.0, speed_percent=50
    )
    assert sdk_frames == ours

    piper.EnableArm(7)
    piper.EmergencyStop(0x01)
    piper.JointMitCtrl(3, 1.0, 2.0, 50, 1.5, 1.0)
    want = [
        (0x471, r.encode_frame(0x471, {"motor": 7, "action": "enable"})),
        (0x150, r.encode_frame(0x150, {"estop": "quick_stop"})),
        (
            0x15C,
            r.encode_frame(
                0x15C, {"pos_rad": 1.0, "vel_radps": 2.0, "kp": 50, "kd": 1.5, "torque_nm": 1.0}
            ),
        ),
    ]
    assert captured(sniff, 3) == want


def test_sdk_reads_our_feedback(bus_pair: tuple[Any, Any]) -> None:
    piper, sniff = bus_pair
    q = [0.1, 0.5, -0.7, 0.3, -0.2, 1.1]
    feedback: list[tuple[int, Mapping[str, object]]] = [
        (0x2A5 + p, {"q_rad": (q[2 * p], q[2 * p + 1])}) for p in range(3)
    ]
    feedback += [
        (
            0x2A1,
            {"ctrl_mode": "can_command", "arm_status": "collision", "mode_feed": "j"}
            | {"err_code": 0x0201},
        ),
        (0x2A8, {"stroke_m": 0.042, "effort_nm": -1.5, "enabled": True}),
        (0x254, {"speed_radps": -1.234, "current_a": 0.5, "position_rad": -1.745}),
        (
            0x262,
            {"voltage_v": 24.6, "driver_temp_c": 35, "motor_temp_c": -3, "enabled": True}
            | {"bus_current_a": 0.15},
        ),
    ]
    for can_id, fields in feedback:
        data = r.encode_frame(can_id, fields)
        sniff.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    sniff.send(can.Message(arbitration_id=0x4AF, data=b"S-V1.8-8", is_extended_id=False))

    want_joints = [round(x * K_ANGLE) for x in q]

    def joints() -> list[int]:
        js = piper.GetArmJointMsgs().joint_state
        return [getattr(js, f"joint_{i}") for i in range(1, 7)]

    wait_for(lambda: joints() == want_joints)
    wait_for(lambda: piper.GetPiperFirmwareVersion() == "S-V1.8-8")
    s = piper.GetArmStatus().arm_status
    assert (s.ctrl_mode, s.arm_status, s.mode_feed, s.err_code) == (1, 7, 1, 0x0201)
    g = piper.GetArmGripperMsgs().gripper_state
    assert (g.grippers_angle, g.grippers_effort) == (42000, -1500)
    h = piper.GetArmHighSpdInfoMsgs().motor_4
    assert (h.motor_speed, h.current, h.pos) == (-1234, 500, -1745)
    lo = piper.GetArmLowSpdInfoMsgs().motor_2
    assert (lo.vol, lo.foc_temp, lo.motor_temp, lo.bus_current) == (246, 35, -3, 150)
    assert lo.foc_status.driver_enable_status
