"""What the emulated PiPER puts on the bus: feedback frames built from a dynamics state, and
the replies to configuration queries. Pure functions over plain values; no bus, no threads.

Units are SI in and out; the Rust codec does the wire scaling (``encode_frame``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from cueflow_rt._rust import encode_frame
from cueflow_rt.arm.emulator_dynamics import N_JOINTS, DynamicsState

__all__ = [
    "EFFORT_PER_AMP",
    "HIGH_RATE_IDS",
    "LOW_RATE_IDS",
    "FeedbackExtras",
    "feedback_frames",
    "firmware_reply",
]

# 200 Hz: status, end pose (3), joints (3), gripper, driver high-speed (6) = 14 frames per tick.
HIGH_RATE_IDS = (0x2A1, 0x2A2, 0x2A3, 0x2A4, 0x2A5, 0x2A6, 0x2A7, 0x2A8, *range(0x251, 0x257))
# 40 Hz: driver low-speed (6). 14 x 200 + 6 x 40 = 3,040 frames/s, the arm's figure.
LOW_RATE_IDS = tuple(range(0x261, 0x267))
# piper-sdk: effort (N m) = current (A) x 1.18125 on J1-3, x 0.95844 on J4-6.
EFFORT_PER_AMP = (1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844)
_MAX_CURRENT_A = 32.0  # int16 in 0.001 A


@dataclass(frozen=True)
class FeedbackExtras:
    """Arm-reported conditions that are not part of the dynamics (fault injection)."""

    status_override: str | None = None  # an 0x2A1 arm_status name, e.g. "joint_comm_error"
    comm_error: tuple[bool, ...] = (False,) * N_JOINTS  # 0x2A1 err_code bits 0-5
    over_limit: tuple[bool, ...] = (False,) * N_JOINTS  # extra angle-limit flags, bits 8-13
    mode_feed: str = "j"  # 0x2A1 B2, the move mode last selected by 0x151


def _bits(flags: Sequence[bool]) -> int:
    return sum(1 << j for j, f in enumerate(flags) if f)


def feedback_frames(
    state: DynamicsState, extras: FeedbackExtras, *, with_low_rate: bool
) -> list[tuple[int, bytes]]:
    """The frames of one 200 Hz feedback tick (and the 40 Hz ones when ``with_low_rate``)."""
    status = extras.status_override or state.status.name.lower()
    limit_flags = [a or b for a, b in zip(state.angle_limit_flags, extras.over_limit, strict=True)]
    q, x, r = state.q, state.flange_xyz, state.flange_rpy
    frames = [
        (
            0x2A1,
            encode_frame(
                0x2A1,
                {
                    "ctrl_mode": "can_command" if state.can_control else "standby",
                    "arm_status": status,
                    "mode_feed": extras.mode_feed,
                    "target_reached": state.target_reached,
                    "err_code": (_bits(limit_flags) << 8) | _bits(extras.comm_error),
                },
            ),
        ),
        (0x2A2, encode_frame(0x2A2, {"x_m": float(x[0]), "y_m": float(x[1])})),
        (0x2A3, encode_frame(0x2A3, {"z_m": float(x[2]), "rx_rad": float(r[0])})),
        (0x2A4, encode_frame(0x2A4, {"ry_rad": float(r[1]), "rz_rad": float(r[2])})),
    ]
    for p in range(3):
        pair = (float(q[2 * p]), float(q[2 * p + 1]))
        frames.append((0x2A5 + p, encode_frame(0x2A5 + p, {"q_rad": pair})))
    gripper = {
        "stroke_m": state.gripper_feedback,
        "effort_nm": state.gripper_effort,
        "enabled": state.gripper_enabled,
        "homed": True,
    }
    frames.append((0x2A8, encode_frame(0x2A8, gripper)))
    for j in range(N_JOINTS):
        amps = max(-_MAX_CURRENT_A, min(_MAX_CURRENT_A, state.effort[j] / EFFORT_PER_AMP[j]))
        high = {
            "speed_radps": float(state.qd[j]),
            "current_a": float(amps),
            "position_rad": float(q[j]),
        }
        frames.append((0x251 + j, encode_frame(0x251 + j, high)))
    if with_low_rate:
        collided = status == "collision"
        for j in range(N_JOINTS):
            low = {
                "voltage_v": 24.0,
                "driver_temp_c": 35,
                "motor_temp_c": 30,
                "enabled": state.joint_enabled[j],
                "collision_protection": collided,
                "driver_error": extras.comm_error[j],
                "bus_current_a": 0.0,
            }
            frames.append((0x261 + j, encode_frame(0x261 + j, low)))
    return frames


def firmware_reply(version: str) -> list[tuple[int, bytes]]:
    """The multi-frame 0x4AF reply: 11 frames of ASCII, hardware version at bytes 0-7, the
    software version ``S-Vx.y-z`` at 60-67 and a build date at 68-73 (the layout pyAgxArm's
    test double sends; piper-sdk and our aggregator both take the 8 bytes from "S-V")."""
    if len(version) != 8 or not version.startswith("S-V"):
        raise ValueError(f"firmware version {version!r}: expected 8 characters like S-V1.6-3")
    text = b"H-V1.3-2".ljust(60, b" ") + version.encode("ascii") + b"260101"
    text = text.ljust(88, b" ")
    return [(0x4AF, text[i : i + 8]) for i in range(0, 88, 8)]
