"""What the bridge checks and writes at configure, before anything can move.

1. Feedback arrives (joints and status, fresh).
2. The firmware version (0x4AF) is inside the profile's range: the MIT layout and the joint-zero
   convention depend on it, and a wrong one can cause dangerous motion.
3. The firmware-side limits are written (0x474 angle and speed, 0x475 acceleration, 0x47A crash
   protection, 0x47D gripper max stroke) and read back (0x473, 0x47C, 0x47B, 0x47E), so the arm
   itself enforces a second layer under the bridge's own limits.

The codec reads the replies as they come, whatever the bytes hold (a reply of the real arm must
never fault the drain), so a reply outside what the setters accept (a 52.8 rad/s max speed after
writing 3) is a reading like any other, and it is this comparison that refuses it.
"""

from __future__ import annotations

from dataclasses import dataclass

from cueflow_rt._rust import ArmState, FirmwareVersion, Reading
from cueflow_rt.arm.bus_io import ArmLink
from cueflow_rt.arm.errors import (
    FeedbackTimeoutError,
    FirmwareLimitsMismatchError,
    FirmwareMismatchError,
)
from cueflow_rt.arm.fields import number, numbers
from cueflow_rt.config import ArmProfile

__all__ = ["FirmwareLimitsReadBack", "check_firmware", "wait_for_feedback", "write_firmware_limits"]

N_JOINTS = 6
# One quantum of each field on the wire: 0.1 deg, 0.001 rad/s, 0.01 rad/s^2.
ANGLE_TOLERANCE = 0.1 * 3.141592653589793 / 180.0
SPEED_TOLERANCE = 1e-3
ACCELERATION_TOLERANCE = 1e-2
# 0x47D's other two bytes, written as piper-sdk's defaults.
PENDANT_GAIN_PERCENT = 100
PENDANT_FRICTION = 1


@dataclass(frozen=True)
class FirmwareLimitsReadBack:
    """What the arm answered after the write (SI units, joint order)."""

    min_angle: tuple[float, ...]
    max_angle: tuple[float, ...]
    max_speed: tuple[float, ...]
    max_acceleration: tuple[float, ...]
    crash_levels: tuple[int, ...]
    gripper_max_stroke_mm: int
    pendant_gain_percent: int
    pendant_friction: int  # 0 on firmware without the setting (before S-V1.5-8)


def wait_for_feedback(link: ArmLink, profile: ArmProfile, timeout: float) -> ArmState:
    fresh = 2.0 * profile.safety.feedback_stale_timeout_s

    def ready(s: ArmState) -> bool:
        return (
            s.joints_age_s is not None
            and s.joints_age_s <= fresh
            and s.status is not None
            and s.status.age_s <= fresh
        )

    state = link.wait(ready, timeout)
    if state is None:
        raise FeedbackTimeoutError(
            f"no joint and status feedback from the arm within {timeout:.1f} s on "
            f"{link.bus.channel_info}: check power, wiring, termination, the 1 Mbit/s bitrate "
            "and the channel name"
        )
    return state


def check_firmware(link: ArmLink, profile: ArmProfile, timeout: float) -> FirmwareVersion:
    """Ask for the firmware version (0x4AF) and refuse one the profile does not accept."""
    link.drain()  # frames already here are not the answer
    link.aggregator.reset_firmware()  # an answer must come after this query
    link.send_fields(0x4AF)
    state = link.wait(lambda s: s.firmware is not None, timeout)
    if state is None or state.firmware is None:
        raise FeedbackTimeoutError(
            f"the arm did not report its firmware version within {timeout} s"
        )
    version = state.firmware
    spec = profile.firmware
    if not spec.accepts(version):
        raise FirmwareMismatchError(
            f"the arm reports firmware {version}; profile {profile.name!r} ({profile.source}) "
            f"accepts [{spec.min_version}, {spec.below_version}) with the "
            f"{spec.zero_convention!r} joint zero and the {spec.mit_layout!r} MIT layout. Use a "
            "profile written for this firmware; the bridge will not move this arm"
        )
    link.aggregator.set_protocol(version.protocol)
    return version


def write_firmware_limits(
    link: ArmLink, profile: ArmProfile, timeout: float
) -> FirmwareLimitsReadBack:
    """Write the firmware-side limits, ask for them back, and compare."""
    limits, fw, grip = profile.limits, profile.firmware_limits, profile.gripper
    for j in range(N_JOINTS):
        link.send_fields(
            0x474,
            {
                "motor": j + 1,
                "max_angle_rad": limits.upper[j],
                "min_angle_rad": limits.lower[j],
                "max_speed_radps": fw.max_speed[j],
            },
        )
        link.send_fields(
            0x475, {"motor": j + 1, "apply_acc": True, "max_acc_radps2": fw.max_acceleration[j]}
        )
    link.send_fields(0x47A, {"levels": fw.crash_protection_level})
    link.send_fields(
        0x47D,
        {
            "pendant_gain_percent": PENDANT_GAIN_PERCENT,
            "max_stroke_mm": grip.max_stroke_setting_mm,
            "pendant_friction": PENDANT_FRICTION,
        },
    )
    link.drain()  # replies already queued are older than the write: drained before the stamp
    t_query = link.clock()
    for j in range(N_JOINTS):
        link.send_fields(0x472, {"motor": j + 1, "kind": "angle_and_speed"})
        link.send_fields(0x472, {"motor": j + 1, "kind": "acceleration"})
    link.send_fields(0x477, {"query": "crash_levels"})
    link.send_fields(0x477, {"query": "gripper_pendant"})

    def answered(r: Reading | None) -> bool:
        # A reply counts only if it arrived after the queries (an older one proves nothing).
        return r is not None and r.age_s <= link.clock() - t_query

    def complete(s: ArmState) -> bool:
        return (
            all(answered(r) for r in s.motor_limits)
            and all(answered(r) for r in s.motor_acc_limits)
            and answered(s.crash_levels)
            and answered(s.gripper_pendant)
        )

    state = link.wait(complete, timeout)
    if state is None:
        raise FeedbackTimeoutError(
            f"the arm did not answer the firmware-limit read-back within {timeout} s"
        )
    read = _read_back(state)
    _compare(read, profile)
    return read


def _read_back(state: ArmState) -> FirmwareLimitsReadBack:
    angle = [r for r in state.motor_limits if r is not None]
    acc = [r for r in state.motor_acc_limits if r is not None]
    assert state.crash_levels is not None and state.gripper_pendant is not None
    return FirmwareLimitsReadBack(
        min_angle=tuple(number(r, "min_angle_rad") for r in angle),
        max_angle=tuple(number(r, "max_angle_rad") for r in angle),
        max_speed=tuple(number(r, "max_speed_radps") for r in angle),
        max_acceleration=tuple(number(r, "max_acc_radps2") for r in acc),
        crash_levels=tuple(int(v) for v in numbers(state.crash_levels, "levels")),
        gripper_max_stroke_mm=int(number(state.gripper_pendant, "max_stroke_mm")),
        pendant_gain_percent=int(number(state.gripper_pendant, "pendant_gain_percent")),
        pendant_friction=int(number(state.gripper_pendant, "pendant_friction")),
    )


def _compare(read: FirmwareLimitsReadBack, profile: ArmProfile) -> None:
    limits, fw = profile.limits, profile.firmware_limits
    wrong: list[str] = []

    def close(name: str, got: tuple[float, ...], want: tuple[float, ...], tol: float) -> None:
        for j, (g, w) in enumerate(zip(got, want, strict=True)):
            if abs(g - w) > tol:
                wrong.append(f"joint{j + 1} {name}: wrote {w:.4f}, read {g:.4f}")

    close("min angle", read.min_angle, limits.lower, ANGLE_TOLERANCE)
    close("max angle", read.max_angle, limits.upper, ANGLE_TOLERANCE)
    close("max speed", read.max_speed, fw.max_speed, SPEED_TOLERANCE)
    close("max acceleration", read.max_acceleration, fw.max_acceleration, ACCELERATION_TOLERANCE)
    if read.crash_levels != fw.crash_protection_level:
        wrong.append(f"crash levels: wrote {fw.crash_protection_level}, read {read.crash_levels}")
    if read.gripper_max_stroke_mm != profile.gripper.max_stroke_setting_mm:
        wrong.append(
            f"gripper max stroke: wrote {profile.gripper.max_stroke_setting_mm} mm, "
            f"read {read.gripper_max_stroke_mm} mm"
        )
    if read.pendant_gain_percent != PENDANT_GAIN_PERCENT:
        wrong.append(
            f"gripper pendant gain: wrote {PENDANT_GAIN_PERCENT} %, read {read.pendant_gain_percent} %"
        )
    if read.pendant_friction not in (0, PENDANT_FRICTION):  # 0: firmware without the setting
        wrong.append(
            f"gripper pendant friction: wrote {PENDANT_FRICTION}, read {read.pendant_friction}"
        )
    if wrong:
        raise FirmwareLimitsMismatchError(
            "the arm's firmware limits are not what was written: " + "; ".join(wrong)
        )
