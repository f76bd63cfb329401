"""The arm profile: bus, rates, firmware, kinematics, limits, gripper and safety settings."""

from __future__ import annotations

import enum
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, cast

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import FirmwareVersion, Protocol, ValueRangeError
from cueflow_rt.config._reader import N_JOINTS, FloatTuple, Table, Vec3, open_profile

_ZeroConvention = Literal["new", "old"]


# The two facts the version decides (docs/piper_can.md, "Kinematics and the joint zero"): the
# joint zero, here, and the MIT layout, the codec's (``FirmwareVersion.protocol``).
NEW_ZERO_SINCE = FirmwareVersion(1, 6, 3)
_LAYOUTS = {"v2": Protocol.V2, "v3": Protocol.V3}
_U16_MAX = 0xFFFF  # a version's parts are u16 (the codec's)


@dataclass(frozen=True)
class CanSettings:
    interface: str  # any python-can interface: socketcan, virtual, udp_multicast, ...
    channel: str
    bitrate: int


@dataclass(frozen=True)
class Rates:
    command_hz: float  # the bridge tick and the CAN command-set rate
    action_hz: float  # the policy's action-step rate

    @property
    def command_dt(self) -> float:
        return 1.0 / self.command_hz


@dataclass(frozen=True)
class FirmwareSpec:
    """What the arm's firmware must be; the bridge refuses to activate on anything else."""

    zero_convention: Literal["new", "old"]  # new: fw >= S-V1.6-3 (piper-sdk dh_is_offset=1)
    mit_layout: Literal["v2", "v3"]  # MIT frame packing; v3 from S-V1.8-8
    min_version: FirmwareVersion  # inclusive
    below_version: FirmwareVersion  # exclusive
    mit_enabled: bool

    def accepts(self, version: FirmwareVersion) -> bool:
        return self.min_version <= version < self.below_version

    @property
    def dh_is_offset(self) -> int:
        """piper-sdk's name for the zero convention."""
        return 1 if self.zero_convention == "new" else 0


@dataclass(frozen=True)
class FirmwareLimits:
    """The arm's own second layer: limits written at configure and read back (0x474/5, 0x47A)."""

    write_at_configure: bool
    max_speed: FloatTuple  # rad/s per joint, 0x474 (0..3)
    max_acceleration: FloatTuple  # rad/s^2 per joint, 0x475 (0..5)
    crash_protection_level: tuple[int, ...]  # 0x47A, 0 = off .. 8


@dataclass(frozen=True)
class JointLimits:
    lower: FloatTuple  # rad, the vendor table
    upper: FloatTuple
    margin: FloatTuple  # rad kept clear inside [lower, upper] for every command
    velocity: FloatTuple  # rad/s, smoothing
    acceleration: FloatTuple  # rad/s^2
    jerk: FloatTuple  # rad/s^3

    @property
    def safe_lower(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.lower, dtype=np.float64) + np.asarray(self.margin, dtype=np.float64)

    @property
    def safe_upper(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.upper, dtype=np.float64) - np.asarray(self.margin, dtype=np.float64)


@dataclass(frozen=True)
class GripperSpec:
    """Gripper opening in metres between the jaws (0 = closed); 0x159/0x2A8 units are 0.001 mm."""

    width_min: float
    width_max: float
    max_stroke_setting_mm: int  # 0x47D B1: gripper feedback reads 0 until this is written
    effort: float  # N·m, default grip
    effort_max: float  # N·m, cap on any commanded effort
    velocity: float  # m/s, smoothing
    acceleration: float
    jerk: float
    grasp_width_below: float  # closing and reading below this: something is being grasped
    empty_close_width: float  # closing and reading below this: nothing is in the jaws


@dataclass(frozen=True)
class StagingSettings:
    """Mobile-base staging (``[staging]``): grasp detection from 0x2A8 and the scripted move to
    the holding pose. The width band's edges are :class:`GripperSpec`'s ``empty_close_width``
    and ``grasp_width_below``. A profile without the table, or with ``enabled = false``, runs
    the bridge without staging (a fixed arm)."""

    enabled: bool  # the bridge runs the staging sequence in its loop
    base: str  # the base profile (hw_profiles/bases/<base>.toml) the arm is mounted on
    feedback_max_age_s: float  # older gripper feedback is ignored
    width_hysteresis: float  # m, released only this far outside the width band
    grasp_effort_on: float  # N·m, |effort| at least this to count as squeezing
    grasp_effort_off: float  # N·m, |effort| below this: no longer squeezing
    samples_on: int  # consecutive fresh frames that confirm a grasp
    samples_off: int  # consecutive fresh frames that confirm its loss
    stow_speed_scale: float  # fraction of the smoothing limits for the scripted move
    holding_tolerance: float  # rad per joint: arrived at the holding pose


@dataclass(frozen=True)
class KinematicsSpec:
    urdf_new_zero: Path
    urdf_old_zero: Path
    base_frame: str
    flange_frame: str
    joint_names: tuple[str, ...]
    tcp_xyz: Vec3  # gripper centre in the flange frame, m
    tcp_rpy: Vec3

    def urdf_for(self, zero_convention: Literal["new", "old"]) -> Path:
        return self.urdf_new_zero if zero_convention == "new" else self.urdf_old_zero


@dataclass(frozen=True)
class KeepOutBox:
    """Axis-aligned box in the arm's base frame that no checked point of the arm may enter."""

    name: str
    lower: Vec3
    upper: Vec3

    def contains(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        inside = np.all((p >= np.asarray(self.lower)) & (p <= np.asarray(self.upper)), axis=1)
        return np.asarray(inside, dtype=np.bool_)


@dataclass(frozen=True)
class CheckedPoint:
    """A point fixed to a link (e.g. the wrist camera's body) that keep-out checks include."""

    name: str
    frame: str
    xyz: Vec3


class FaultReaction(enum.Enum):
    HOLD = "hold"  # decelerate within the smoothing limits and hold the pose, powered
    ESTOP = "estop"  # damped e-stop, 0x150 B0 = 0x01
    HOLD_THEN_ESTOP = "hold_then_estop"  # hold, and e-stop if not recovered within a grace time


_REACTIONS = tuple(r.value for r in FaultReaction)


@dataclass(frozen=True)
class FaultReactions:
    no_fresh_chunk: FaultReaction
    target_rejected: FaultReaction
    send_error: FaultReaction
    repeated_send_failures: FaultReaction
    feedback_stale: FaultReaction
    bus_off: FaultReaction
    arm_collision: FaultReaction
    arm_error: FaultReaction
    user_exception: FaultReaction
    signal: FaultReaction

    def __post_init__(self) -> None:
        name = _plain_hold_that_must_estop(lambda n: getattr(self, n))
        if name is not None:
            raise ValueError(f"{name}: {_MUST_ESTOP}")


_MUST_ESTOP = "must end in an e-stop: hold_then_estop or estop"


def _plain_hold_that_must_estop(reaction_of: Callable[[str], FaultReaction]) -> str | None:
    """The first of user_exception and signal mapped to a plain hold, or None. These two end
    the program (fail_safe, a stop signal): a hold would never end, or end with a powered arm
    that nothing commands any more."""
    for name in ("user_exception", "signal"):
        if reaction_of(name) is FaultReaction.HOLD:
            return name
    return None


@dataclass(frozen=True)
class SafetySettings:
    step_clamp_joint: FloatTuple  # rad, max |command - latest feedback| per joint per tick
    step_clamp_gripper: float  # m
    command_timeout_s: float  # no fresh chunk for this long: decelerate and hold
    feedback_stale_timeout_s: float  # no joint feedback for this long: e-stop
    hold_then_estop_s: float  # grace time of HOLD_THEN_ESTOP
    max_consecutive_send_failures: int
    speed_percent: int  # 0x151 B2, the firmware's own speed cap
    rest_pose: FloatTuple  # rad; disable and reset are allowed only near it
    rest_gripper_width: float
    rest_tolerance: float  # rad, max |q - rest| per joint to count as at rest
    keep_out: tuple[KeepOutBox, ...]
    checked_points: tuple[CheckedPoint, ...]
    segment_samples: int  # points checked along each link segment, ends excluded
    fault_reactions: FaultReactions


@dataclass(frozen=True)
class ArmProfile:
    name: str
    model: str
    source: Path
    can: CanSettings
    rates: Rates
    firmware: FirmwareSpec
    firmware_limits: FirmwareLimits
    kinematics: KinematicsSpec
    limits: JointLimits
    gripper: GripperSpec
    safety: SafetySettings
    staging: StagingSettings | None  # None: the profile has no [staging] table

    @property
    def urdf_path(self) -> Path:
        """The URDF for the zero convention this profile's firmware uses."""
        return self.kinematics.urdf_for(self.firmware.zero_convention)


def load_arm_profile(name_or_path: str | os.PathLike[str]) -> ArmProfile:
    """Load ``hw_profiles/<name>/arm.toml`` (or a path) into an :class:`ArmProfile`."""
    root, path = open_profile("arm", name_or_path)
    name = root.string("name")
    model = root.string("model")
    can = _parse_can(root.table("can"))
    rates = _parse_rates(root.table("rates"))
    firmware = _parse_firmware(root.table("firmware"))
    kinematics = _parse_kinematics(root.table("kinematics"))
    limits = _parse_limits(root.table("limits"))
    firmware_limits = _parse_firmware_limits(root.table("firmware_limits"), limits)
    gripper = _parse_gripper(root.table("gripper"))
    safety = _parse_safety(root.table("safety"), limits, gripper, rates)
    staging = _parse_staging(root.table("staging"), gripper) if root.has("staging") else None
    root.done()
    return ArmProfile(
        name,
        model,
        path,
        can,
        rates,
        firmware,
        firmware_limits,
        kinematics,
        limits,
        gripper,
        safety,
        staging,
    )


def _parse_can(t: Table) -> CanSettings:
    out = CanSettings(
        t.string("interface"), t.string("channel"), t.integer("bitrate", 10_000, 1_000_000)
    )
    t.done()
    return out


def _parse_rates(t: Table) -> Rates:
    out = Rates(
        t.number("command_hz", positive=True, hi=1000.0), t.number("action_hz", positive=True)
    )
    if out.action_hz > out.command_hz:
        raise t.error("action_hz", "the action rate cannot exceed the command rate")
    t.done()
    return out


def _parse_version(t: Table, key: str) -> FirmwareVersion:
    text = t.string(key)
    try:
        return FirmwareVersion.parse(text)
    except ValueRangeError:
        raise t.error(key, f"firmware version {text!r}: expected the form S-V1.6-3") from None


def _last_before(version: FirmwareVersion) -> FirmwareVersion | None:
    """The highest version below ``version`` (the last an exclusive bound accepts), or None."""
    major, minor, patch = version.major, version.minor, version.patch
    if patch > 0:
        return FirmwareVersion(major, minor, patch - 1)
    if minor > 0:
        return FirmwareVersion(major, minor - 1, _U16_MAX)
    if major > 0:
        return FirmwareVersion(major - 1, _U16_MAX, _U16_MAX)
    return None


def _parse_firmware(t: Table) -> FirmwareSpec:
    out = FirmwareSpec(
        zero_convention=cast(_ZeroConvention, t.choice("zero_convention", ("new", "old"))),
        mit_layout=cast(Literal["v2", "v3"], t.choice("mit_layout", ("v2", "v3"))),
        min_version=_parse_version(t, "min_version"),
        below_version=_parse_version(t, "below_version"),
        mit_enabled=t.flag("mit_enabled"),
    )
    if not out.min_version < out.below_version:
        raise t.error("below_version", f"must be above min_version {out.min_version}")
    # The version range must not straddle a change of zero convention or MIT layout, else the
    # profile would accept firmware whose kinematics or MIT packing it does not describe.
    if out.zero_convention == "new" and out.min_version < NEW_ZERO_SINCE:
        raise t.error("min_version", f"the new zero convention needs firmware >= {NEW_ZERO_SINCE}")
    if out.zero_convention == "old" and out.below_version > NEW_ZERO_SINCE:
        raise t.error("below_version", f"the old zero convention ends at {NEW_ZERO_SINCE}")
    # The MIT layout of a version is the codec's (Protocol.from_firmware): the range's lowest
    # and highest versions must both speak the profile's layout.
    layout = _LAYOUTS[out.mit_layout]
    if out.min_version.protocol != layout:
        raise t.error("min_version", f"{out.min_version} does not speak the {out.mit_layout} "
                      "MIT layout")  # fmt: skip
    last = _last_before(out.below_version)
    if last is not None and last.protocol != layout:
        raise t.error("below_version", f"the range accepts {last}, which does not speak the "
                      f"{out.mit_layout} MIT layout")  # fmt: skip
    t.done()
    return out


def _parse_kinematics(t: Table) -> KinematicsSpec:
    urdf = t.table("urdf")
    new_zero, old_zero = urdf.file("new_zero"), urdf.file("old_zero")
    urdf.done()
    out = KinematicsSpec(
        urdf_new_zero=new_zero,
        urdf_old_zero=old_zero,
        base_frame=t.string("base_frame"),
        flange_frame=t.string("flange_frame"),
        joint_names=t.strings("joint_names", N_JOINTS),
        tcp_xyz=t.vec3("tcp_xyz"),
        tcp_rpy=t.vec3("tcp_rpy"),
    )
    t.done()
    return out


def _parse_limits(t: Table) -> JointLimits:
    lower = t.numbers("joint_min", N_JOINTS)
    upper = t.numbers("joint_max", N_JOINTS)
    margin = t.numbers("joint_margin", N_JOINTS, lo=0.0)
    for i in range(N_JOINTS):
        if not lower[i] < upper[i]:
            raise t.error("joint_max", f"entry {i}: {upper[i]} is not above joint_min {lower[i]}")
        if not lower[i] + margin[i] < upper[i] - margin[i]:
            raise t.error("joint_margin", f"entry {i}: the margin leaves no range")
    out = JointLimits(
        lower,
        upper,
        margin,
        velocity=t.numbers("velocity", N_JOINTS, positive=True),
        acceleration=t.numbers("acceleration", N_JOINTS, positive=True),
        jerk=t.numbers("jerk", N_JOINTS, positive=True),
    )
    t.done()
    return out


def _parse_firmware_limits(t: Table, limits: JointLimits) -> FirmwareLimits:
    out = FirmwareLimits(
        write_at_configure=t.flag("write_at_configure"),
        max_speed=t.numbers("max_speed", N_JOINTS, hi=3.0, positive=True),
        max_acceleration=t.numbers("max_acceleration", N_JOINTS, hi=5.0, positive=True),
        crash_protection_level=t.integers("crash_protection_level", N_JOINTS, 0, 8),
    )
    # The firmware layer sits outside the smoothing limits; below them it would fight Ruckig.
    for i in range(N_JOINTS):
        if out.max_speed[i] < limits.velocity[i]:
            raise t.error("max_speed", f"entry {i}: below the smoothing velocity limit")
        if out.max_acceleration[i] < limits.acceleration[i]:
            raise t.error("max_acceleration", f"entry {i}: below the smoothing acceleration limit")
    t.done()
    return out


def _parse_gripper(t: Table) -> GripperSpec:
    out = GripperSpec(
        width_min=t.number("width_min", lo=0.0),
        width_max=t.number("width_max", positive=True, hi=0.1),
        max_stroke_setting_mm=t.integer("max_stroke_setting_mm", 1, 255),
        effort=t.number("effort", lo=0.0, hi=5.0),
        effort_max=t.number("effort_max", lo=0.0, hi=5.0),
        velocity=t.number("velocity", positive=True),
        acceleration=t.number("acceleration", positive=True),
        jerk=t.number("jerk", positive=True),
        grasp_width_below=t.number("grasp_width_below", lo=0.0),
        empty_close_width=t.number("empty_close_width", lo=0.0),
    )
    if not out.width_min < out.width_max:
        raise t.error("width_max", "must be above width_min")
    if out.effort > out.effort_max:
        raise t.error("effort", f"above effort_max {out.effort_max}")
    if not out.empty_close_width < out.grasp_width_below <= out.width_max:
        raise t.error("grasp_width_below", "expected empty_close_width < it <= width_max")
    t.done()
    return out


def _parse_staging(t: Table, gripper: GripperSpec) -> StagingSettings:
    out = StagingSettings(
        enabled=t.flag("enabled"),
        base=t.string("base"),
        feedback_max_age_s=t.number("feedback_max_age_s", positive=True),
        width_hysteresis=t.number("width_hysteresis", lo=0.0),
        grasp_effort_on=t.number("grasp_effort_on", positive=True, hi=5.0),
        grasp_effort_off=t.number("grasp_effort_off", lo=0.0, hi=5.0),
        samples_on=t.integer("samples_on", 1, 1000),
        samples_off=t.integer("samples_off", 1, 1000),
        stow_speed_scale=t.number("stow_speed_scale", positive=True, hi=1.0),
        holding_tolerance=t.number("holding_tolerance", positive=True),
    )
    if not gripper.empty_close_width + out.width_hysteresis < gripper.grasp_width_below:
        raise t.error("width_hysteresis", "leaves no width band above [gripper] empty_close_width")
    if out.grasp_effort_off >= out.grasp_effort_on:
        raise t.error("grasp_effort_off", "must be below grasp_effort_on (hysteresis)")
    if out.grasp_effort_on > gripper.effort:
        raise t.error("grasp_effort_on", f"above the grip effort {gripper.effort}: never reached")
    t.done()
    return out


def _parse_safety(
    t: Table, limits: JointLimits, gripper: GripperSpec, rates: Rates
) -> SafetySettings:
    rest_pose = t.numbers("rest_pose", N_JOINTS)
    q = np.asarray(rest_pose)
    if np.any(q < limits.safe_lower) or np.any(q > limits.safe_upper):
        raise t.error("rest_pose", "outside the joint limits less their margin")
    rest_gripper = t.number("rest_gripper_width", gripper.width_min, gripper.width_max)

    boxes = []
    for box in t.tables("keep_out"):
        lower, upper = box.vec3("min"), box.vec3("max")
        if not all(a < b for a, b in zip(lower, upper, strict=True)):
            raise box.error("max", "every entry must be above min")
        boxes.append(KeepOutBox(box.string("name"), lower, upper))
        box.done()
    points = []
    for point in t.tables("checked_points"):
        points.append(CheckedPoint(point.string("name"), point.string("frame"), point.vec3("xyz")))
        point.done()

    reactions_table = t.table("fault_reactions")
    chosen = {
        name: FaultReaction(reactions_table.choice(name, _REACTIONS))
        for name in FaultReactions.__dataclass_fields__
    }
    if (name := _plain_hold_that_must_estop(chosen.__getitem__)) is not None:
        raise reactions_table.error(name, _MUST_ESTOP)  # named in the profile's own terms
    reactions = FaultReactions(**chosen)
    reactions_table.done()

    out = SafetySettings(
        step_clamp_joint=t.numbers("step_clamp_joint", N_JOINTS, positive=True),
        step_clamp_gripper=t.number("step_clamp_gripper", positive=True),
        command_timeout_s=t.number("command_timeout_s", positive=True),
        feedback_stale_timeout_s=t.number("feedback_stale_timeout_s", positive=True),
        hold_then_estop_s=t.number("hold_then_estop_s", positive=True),
        max_consecutive_send_failures=t.integer("max_consecutive_send_failures", 1),
        speed_percent=t.integer("speed_percent", 1, 100),
        rest_pose=rest_pose,
        rest_gripper_width=rest_gripper,
        rest_tolerance=t.number("rest_tolerance", positive=True),
        keep_out=tuple(boxes),
        checked_points=tuple(points),
        segment_samples=t.integer("segment_samples", 0, 100),
        fault_reactions=reactions,
    )
    # A per-tick clamp tighter than one tick at full smoothing speed would make the clamp, not
    # Ruckig, shape every motion.
    for i in range(N_JOINTS):
        if out.step_clamp_joint[i] < limits.velocity[i] * rates.command_dt:
            raise t.error("step_clamp_joint", f"entry {i}: below one tick at the velocity limit")
    if out.feedback_stale_timeout_s < 2 * rates.command_dt:
        raise t.error("feedback_stale_timeout_s", "shorter than two command ticks")
    t.done()
    return out
