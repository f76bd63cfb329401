"""Our PiPER codec against the PyPI ``piper-sdk`` 0.6.2 codec (``C_PiperParserV2``).

Seeded random inputs: every frame the SDK can encode, our bytes equal its bytes; every feedback
frame the SDK decodes, our SI values equal its integers times the documented scale.
"""

from __future__ import annotations

import math
import random
import warnings
from collections.abc import Mapping
from typing import Any

import pytest

from cueflow_rt import _rust as r

can = pytest.importorskip("can")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    sdk_msgs = pytest.importorskip("piper_sdk.piper_msgs.msg_v2")
    sdk_proto = pytest.importorskip("piper_sdk.protocol.protocol_v2")

PARSER = sdk_proto.C_PiperParserV2()
N = 300  # random cases per frame type
K_ANGLE = 180000.0 / math.pi  # 0.001 degree per rad, exactly as the codec computes it


def round_away(x: float) -> int:
    """Round half away from zero, as the codec (Rust f64::round) does."""
    t = math.trunc(x)
    if abs(x - t) >= 0.5:
        t += 1 if x > 0 else -1
    return int(t)


def sdk_encode(type_name: str, part: str, **attrs: Any) -> tuple[int, bytes]:
    msg = sdk_msgs.PiperMessage()
    msg.type_ = getattr(sdk_msgs.ArmMsgType, type_name)
    sub = getattr(msg, part)
    for key, value in attrs.items():
        setattr(sub, key, value)
    frame = can.Message()
    assert PARSER.EncodeMessage(msg, frame)
    return frame.arbitration_id, bytes(frame.data)


def sdk_decode(can_id: int, data: bytes) -> Any:
    msg = sdk_msgs.PiperMessage()
    assert PARSER.DecodeMessage(can.Message(arbitration_id=can_id, data=data), msg)
    return msg


def ours(can_id: int, fields: Mapping[str, object], protocol: r.Protocol = r.Protocol.V2) -> bytes:
    return r.encode_frame(can_id, fields, protocol)


def decoded(can_id: int, data: bytes) -> r.Frame:
    frame = r.decode_frame(can_id, data)
    assert isinstance(frame, r.Frame), frame
    return frame


def num(frame: r.Frame, key: str) -> float:
    value = frame[key]
    assert isinstance(value, int | float) and not isinstance(value, bool), (key, value)
    return float(value)


@pytest.fixture
def rng() -> random.Random:
    return random.Random(20260214)


def test_joint_ctrl(rng: random.Random) -> None:
    types = ["PiperMsgJointCtrl_12", "PiperMsgJointCtrl_34", "PiperMsgJointCtrl_56"]
    for _ in range(N):
        q = [rng.uniform(-3.2, 3.2) for _ in range(6)]
        ints = [round_away(x * K_ANGLE) for x in q]
        frames = r.encode_joint_command(q, speed_percent=rng.randint(0, 100))
        for pair in range(3):
            kw = {
                f"joint_{2 * pair + 1}": ints[2 * pair],
                f"joint_{2 * pair + 2}": ints[2 * pair + 1],
            }
            want = sdk_encode(types[pair], "arm_joint_ctrl", **kw)
            assert frames[1 + pair] == want
            assert ours(0x155 + pair, {"q_rad": (q[2 * pair], q[2 * pair + 1])}) == want[1]


def test_mode_ctrl_and_command_set_header(rng: random.Random) -> None:
    for _ in range(N):
        ctrl = rng.choice([0, 1, 3, 4, 7])
        move = rng.randint(0, 5)
        speed = rng.randint(0, 100)
        mit = rng.choice([0x00, 0xAD, 0xFF])
        dwell = rng.randint(0, 255)
        mount = rng.randint(0, 3)
        want = sdk_encode(
            "PiperMsgMotionCtrl_2",
            "arm_motion_ctrl_2",
            ctrl_mode=ctrl,
            move_mode=move,
            move_spd_rate_ctrl=speed,
            mit_mode=mit,
            residence_time=dwell,
            installation_pos=mount,
        )
        fields = {
            "ctrl_mode": ctrl,
            "move_mode": move,
            "speed_percent": speed,
            "mit_mode": mit,
            "offline_dwell_s": dwell,
            "mounting": mount,
        }
        assert ours(0x151, fields) == want[1]
    # The command set's header is MotionCtrl_2(1, 1, speed, 0x00 or 0xAD).
    for high_follow, mit in ((False, 0x00), (True, 0xAD)):
        frames = r.encode_joint_command([0.0] * 6, speed_percent=37, high_follow=high_follow)
        assert frames[0] == sdk_encode(
            "PiperMsgMotionCtrl_2",
            "arm_motion_ctrl_2",
            ctrl_mode=1,
            move_mode=1,
            move_spd_rate_ctrl=37,
            mit_mode=mit,
        )


def test_motion_ctrl_1(rng: random.Random) -> None:
    for _ in range(N):
        e, t, d = rng.randint(0, 2), rng.randint(0, 8), rng.randint(0, 7)
        want = sdk_encode(
            "PiperMsgMotionCtrl_1",
            "arm_motion_ctrl_1",
            emergency_stop=e,
            track_ctrl=t,
            grag_teach_ctrl=d,
        )
        assert ours(0x150, {"estop": e, "trajectory": t, "drag_teach": d}) == want[1]


def test_end_pose_ctrl(rng: random.Random) -> None:
    names = [("x_m", "y_m"), ("z_m", "rx_rad"), ("ry_rad", "rz_rad")]
    types = [f"PiperMsgMotionCtrlCartesian_{i}" for i in (1, 2, 3)]
    for _ in range(N):
        xyz = [rng.uniform(-0.8, 0.8) for _ in range(3)]
        rpy = [rng.uniform(-math.pi, math.pi) for _ in range(3)]
        si = xyz + rpy
        ints = [round_away(v * 1e6) for v in xyz] + [round_away(v * K_ANGLE) for v in rpy]
        keys = ["X_axis", "Y_axis", "Z_axis", "RX_axis", "RY_axis", "RZ_axis"]
        for part in range(3):
            kw = {keys[2 * part]: ints[2 * part], keys[2 * part + 1]: ints[2 * part + 1]}
            want = sdk_encode(types[part], "arm_motion_ctrl_cartesian", **kw)
            a, b = names[part]
            assert ours(0x152 + part, {a: si[2 * part], b: si[2 * part + 1]}) == want[1]


def test_gripper_ctrl(rng: random.Random) -> None:
    for _ in range(N):
        stroke = rng.uniform(0.0, 0.1)
        effort = rng.uniform(0.0, 5.0)
        enable = rng.randint(0, 3)
        zero = rng.choice([0x00, 0xAE])
        want = sdk_encode(
            "PiperMsgGripperCtrl",
            "arm_gripper_ctrl",
            grippers_angle=round_away(stroke * 1e6),
            grippers_effort=round_away(effort * 1e3),
            status_code=enable,
            set_zero=zero,
        )
        fields = {
            "stroke_m": stroke,
            "effort_nm": effort,
            "enable": enable,
            "set_zero": zero == 0xAE,
        }
        assert ours(0x159, fields) == want[1]
        if zero == 0:
            cmd = r.encode_joint_command(
                [0.0] * 6,
                gripper_m=stroke,
                gripper_effort_nm=effort,
                gripper_enable=["disable", "enable", "disable_clear_errors", "enable_clear_errors"][
                    enable
                ],
            )
            assert cmd[4] == want


MIT_RANGES = {
    "pos_rad": (-12.5, 12.5, 16),
    "vel_radps": (-45.0, 45.0, 12),
    "kp": (0.0, 500.0, 12),
    "kd": (-5.0, 5.0, 12),
    "torque_nm": (-8.0, 8.0, 8),
}


def test_mit_v2(rng: random.Random) -> None:
    sdk_names = {"pos_rad": "pos_ref", "vel_radps": "vel_ref", "kp": "kp", "kd": "kd"}
    sdk_names["torque_nm"] = "t_ref"
    for _ in range(N):
        joint = rng.randint(1, 6)
        values = {k: rng.uniform(lo, hi) for k, (lo, hi, _) in MIT_RANGES.items()}
        ints = {
            sdk_names[k]: PARSER.FloatToUint(values[k], lo, hi, bits)
            for k, (lo, hi, bits) in MIT_RANGES.items()
        }
        want = sdk_encode(f"PiperMsgJointMitCtrl_{joint}", "arm_joint_mit_ctrl", **ints)
        assert want[0] == 0x159 + joint
        assert ours(0x159 + joint, dict(values)) == want[1]


def test_config_frames(rng: random.Random) -> None:
    for _ in range(N):
        m = rng.randint(1, 6)
        max_a, min_a = rng.randint(-1800, 1800), rng.randint(-1800, 1800)
        spd = rng.randint(0, 3000)
        want = sdk_encode(
            "PiperMsgMotorAngleLimitMaxSpdSet",
            "arm_motor_angle_limit_max_spd_set",
            motor_num=m,
            max_angle_limit=max_a,
            min_angle_limit=min_a,
            max_joint_spd=spd,
        )
        d = math.pi / 1800.0  # rad per 0.1 degree
        fields: dict[str, object] = {
            "motor": m,
            "max_angle_rad": max_a * d,
            "min_angle_rad": min_a * d,
            "max_speed_radps": spd / 1000.0,
        }
        assert ours(0x474, fields) == want[1]

        motor = rng.randint(1, 7)
        acc = rng.choice([rng.randint(0, 500), 0x7FFF])
        flags = [rng.choice([0, 0xAE]) for _ in range(3)]
        want = sdk_encode(
            "PiperMsgJointConfig",
            "arm_joint_config",
            joint_motor_num=motor,
            set_motor_current_pos_as_zero=flags[0],
            acc_param_config_is_effective_or_not=flags[1],
            max_joint_acc=acc,
            clear_joint_err=flags[2],
        )
        fields = {
            "motor": motor,
            "set_zero": flags[0] == 0xAE,
            "apply_acc": flags[1] == 0xAE,
            "max_acc_radps2": None if acc == 0x7FFF else acc / 100.0,
            "clear_errors": flags[2] == 0xAE,
        }
        assert ours(0x475, fields) == want[1]

        q, s, p48, valid, load = (
            rng.randint(0, 4),
            rng.randint(0, 2),
            rng.randint(0, 2),
            rng.choice([0, 0xAE]),
            rng.randint(0, 3),
        )
        want = sdk_encode(
            "PiperMsgParamEnquiryAndConfig",
            "arm_param_enquiry_and_config",
            param_enquiry=q,
            param_setting=s,
            data_feedback_0x48x=p48,
            end_load_param_setting_effective=valid,
            set_end_load=load,
        )
        fields = {
            "query": q,
            "reset": s,
            "periodic_48x": p48,
            "payload_valid": valid == 0xAE,
            "payload": load,
        }
        assert ours(0x477, fields) == want[1]

        levels = [rng.randint(0, 8) for _ in range(6)]
        want = sdk_encode(
            "PiperMsgCrashProtectionRatingConfig",
            "arm_crash_protection_rating_config",
            **{f"joint_{i + 1}_protection_level": lv for i, lv in enumerate(levels)},
        )
        assert ours(0x47A, {"levels": levels}) == want[1]

        gain, stroke, fric = rng.randint(100, 200), rng.choice([0, 70, 100]), rng.randint(1, 10)
        want = sdk_encode(
            "PiperMsgGripperTeachingPendantParamConfig",
            "arm_gripper_teaching_param_config",
            teaching_range_per=gain,
            max_range_config=stroke,
            teaching_friction=fric,
        )
        fields = {"pendant_gain_percent": gain, "max_stroke_mm": stroke, "pendant_friction": fric}
        assert ours(0x47D, fields) == want[1]

        vals = [rng.choice([rng.randint(0, 0x7FFE), 0x7FFF]) for _ in range(4)]
        names = ["end_max_linear_vel", "end_max_angular_vel", "end_max_linear_acc"]
        names.append("end_max_angular_acc")
        want = sdk_encode(
            "PiperMsgEndVelAccParamConfig",
            "arm_end_vel_acc_param_config",
            **dict(zip(names, vals, strict=True)),
        )
        keys = ["linear_vel_mps", "angular_vel_radps", "linear_acc_mps2", "angular_acc_radps2"]
        fields = {k: None if v == 0x7FFF else v / 1000.0 for k, v in zip(keys, vals, strict=True)}
        assert ours(0x479, fields) == want[1]

        motor, flag = rng.choice([1, 2, 3, 4, 5, 6, 7, 0xFF]), rng.choice([1, 2])
        want = sdk_encode(
            "PiperMsgMotorEnableDisableConfig",
            "arm_motor_enable",
            motor_num=motor,
            enable_flag=flag,
        )
        assert ours(0x471, {"motor": motor, "action": flag}) == want[1]

        m, what = rng.randint(1, 6), rng.choice([1, 2])
        want = sdk_encode(
            "PiperMsgSearchMotorMaxAngleSpdAccLimit",
            "arm_search_motor_max_angle_spd_acc_limit",
            motor_num=m,
            search_content=what,
        )
        assert ours(0x472, {"motor": m, "kind": what}) == want[1]

        role = rng.choice([0xFA, 0xFC])
        offs = [rng.choice([0, 0x10, 0x20]) for _ in range(3)]
        want = sdk_encode(
            "PiperMsgMasterSlaveModeConfig",
            "arm_ms_config",
            linkage_config=role,
            feedback_offset=offs[0],
            ctrl_offset=offs[1],
            linkage_offset=offs[2],
        )
        fields = {
            "role": role,
            "feedback_offset": offs[0],
            "ctrl_offset": offs[1],
            "linkage_offset": offs[2],
        }
        assert ours(0x470, fields) == want[1]

        point = rng.randint(1, 3)
        want = sdk_encode(
            "PiperMsgCircularPatternCoordNumUpdateCtrl",
            "arm_circular_ctrl",
            instruction_num=point,
        )
        assert ours(0x158, {"point": point}) == want[1]


def rand_bytes(rng: random.Random) -> bytes:
    return bytes(rng.randrange(256) for _ in range(8))


def test_decode_feedback_matches_sdk(rng: random.Random) -> None:
    for _ in range(N):
        data = rand_bytes(rng)
        for pair in range(3):
            fb = sdk_decode(0x2A5 + pair, data).arm_joint_feedback
            want = [getattr(fb, f"joint_{2 * pair + 1}"), getattr(fb, f"joint_{2 * pair + 2}")]
            got = decoded(0x2A5 + pair, data)["q_rad"]
            assert isinstance(got, tuple)
            assert [round_away(x * K_ANGLE) for x in got] == want
            pose = sdk_decode(0x2A2 + pair, data).arm_end_pose
            keys = [("X_axis", "Y_axis"), ("Z_axis", "RX_axis"), ("RY_axis", "RZ_axis")][pair]
            ours_pose = list(decoded(0x2A2 + pair, data).fields.values())
            scales = [(1e6, 1e6), (1e6, K_ANGLE), (K_ANGLE, K_ANGLE)][pair]
            for key, value, scale in zip(keys, ours_pose, scales, strict=True):
                assert isinstance(value, float)
                assert round_away(value * scale) == getattr(pose, key)

        g = sdk_decode(0x2A8, data).gripper_feedback
        f = decoded(0x2A8, data)
        assert round_away(num(f, "stroke_m") * 1e6) == g.grippers_angle
        assert round_away(num(f, "effort_nm") * 1e3) == g.grippers_effort
        assert f["enabled"] == bool(g.status_code & 0x40)

        for j in range(6):
            h = getattr(sdk_decode(0x251 + j, data), f"arm_high_spd_feedback_{j + 1}")
            f = decoded(0x251 + j, data)
            assert round_away(num(f, "speed_radps") * 1e3) == h.motor_speed
            assert round_away(num(f, "current_a") * 1e3) == h.current
            assert round_away(num(f, "position_rad") * 1e3) == h.pos
            low = getattr(sdk_decode(0x261 + j, data), f"arm_low_spd_feedback_{j + 1}")
            f = decoded(0x261 + j, data)
            assert round_away(num(f, "voltage_v") * 10) == low.vol
            assert f["driver_temp_c"] == low.foc_temp
            assert f["motor_temp_c"] == low.motor_temp
            assert f["enabled"] == bool(low.foc_status_code & 0x40)
            assert round_away(num(f, "bus_current_a") * 1e3) == low.bus_current

        # Replies whose first byte is a motor number 1-6.
        reply = bytes([rng.randint(1, 6)]) + data[1:]
        lim = sdk_decode(0x473, reply).arm_feedback_current_motor_angle_limit_max_spd
        f = decoded(0x473, reply)
        assert f["motor"] == lim.motor_num
        assert round_away(num(f, "max_angle_rad") * 1800 / math.pi) == lim.max_angle_limit
        assert round_away(num(f, "min_angle_rad") * 1800 / math.pi) == lim.min_angle_limit
        assert round_away(num(f, "max_speed_radps") * 1e3) == lim.max_joint_spd
        acc = sdk_decode(0x47C, reply).arm_feedback_current_motor_max_acc_limit
        f = decoded(0x47C, reply)
        assert round_away(num(f, "max_acc_radps2") * 100) == acc.max_joint_acc

        levels = bytes(rng.randint(0, 8) for _ in range(6)) + data[6:]
        crash = sdk_decode(0x47B, levels).arm_crash_protection_rating_feedback
        want = [getattr(crash, f"joint_{i}_protection_level") for i in range(1, 7)]
        assert decoded(0x47B, levels)["levels"] == tuple(want)

        pend = sdk_decode(0x47E, data).arm_gripper_teaching_param_feedback
        f = decoded(0x47E, data)
        assert (f["pendant_gain_percent"], f["max_stroke_mm"], f["pendant_friction"]) == (
            pend.teaching_range_per,
            pend.max_range_config,
            pend.teaching_friction,
        )


def test_decode_status_matches_sdk(rng: random.Random) -> None:
    ctrl_names = ["standby", "can_command", "teach", "ethernet", "wifi", "remote"]
    ctrl_names += ["linkage_teach", "offline_trajectory"]
    move_names = ["p", "j", "l", "c", "mit", "cpv"]
    for _ in range(N):
        data = bytes(
            [
                rng.randint(0, 7),
                rng.randint(0, 15),
                rng.randint(0, 5),
                rng.randint(0, 7),
                rng.randint(0, 1),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(256),
            ]
        )
        s = sdk_decode(0x2A1, data).arm_status_msgs
        f = decoded(0x2A1, data)
        assert f["ctrl_mode"] == ctrl_names[s.ctrl_mode]
        assert f["mode_feed"] == move_names[s.mode_feed]
        assert f["teach_state"] == s.teach_status
        assert f["target_reached"] == (s.motion_status == 0)
        assert f["trajectory_point_index"] == s.trajectory_num
        assert f["err_code"] == s.err_code
