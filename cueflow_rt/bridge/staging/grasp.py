"""Grasp detection from the gripper's feedback (0x2A8), with hysteresis, for mobile-base staging.

A grasp is the jaws squeezing something: the gripper enabled, the opening inside the width band
(above the empty-close width, where the jaws stop with nothing between them, and at most
``grasp_width_below``) and the effort at least ``grasp_effort_on``. It is confirmed after
``samples_on`` consecutive fresh frames that all say so, and lost after ``samples_off``
consecutive fresh frames that say the opposite (disabled, opening past either edge of the band by
``width_hysteresis``, or effort below ``grasp_effort_off``). A frame between the two thresholds
breaks a run in either direction, so noise at a threshold cannot flip the state back and forth.

Only fresh frames count: a reading older than ``feedback_max_age_s`` (the aggregator's age) is
ignored and breaks any run, and the same frame seen again (the detector runs at the tick rate,
the gripper reports at about the same rate) is not new evidence.

Plain state, one :meth:`GraspDetector.update` per cycle that returns a status value; nothing here
raises in the hot path.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from cueflow_rt._rust import ArmState
from cueflow_rt.config import ProfileError
from cueflow_rt.config.arm import ArmProfile, StagingSettings

__all__ = [
    "GraspDetector",
    "GraspStatus",
    "GripperFeedback",
    "gripper_feedback",
    "staging_settings",
]

# Two readings whose receive times differ by less than this are the same frame (the time is
# recovered as now - age, which is exact only to rounding).
_SAME_FRAME_S = 1e-6


@dataclass(frozen=True, slots=True)
class GripperFeedback:
    """One 0x2A8 reading as the aggregator holds it."""

    width_m: float  # opening between the jaws
    effort_nm: float  # grip torque; its sign depends on the closing direction, so |effort| counts
    enabled: bool  # status bit 6
    stamp: float  # when it was received, on the caller's clock
    age_s: float  # how old it is now


def gripper_feedback(state: ArmState, now: float) -> GripperFeedback | None:
    """The gripper reading of an aggregator state taken at ``now``; None if none has arrived."""
    reading = state.gripper
    if reading is None:
        return None
    fields = reading.fields
    width, effort, enabled = fields.get("stroke_m"), fields.get("effort_nm"), fields.get("enabled")
    if not isinstance(width, float) or not isinstance(effort, float):
        return None
    age = reading.age_s
    return GripperFeedback(width, effort, enabled is True, now - age, age)


def staging_settings(profile: ArmProfile) -> StagingSettings:
    """The profile's ``[staging]`` table; ProfileError when it has none (a fixed arm)."""
    if profile.staging is None:
        raise ProfileError(profile.source, "staging", "missing: the profile defines no staging")
    return profile.staging


class GraspStatus(enum.Enum):
    NO_GRASP = "no_grasp"  # nothing held (a run toward a grasp may be under way)
    GRASP_DETECTED = "grasp_detected"  # this frame confirmed a grasp
    GRASPED = "grasped"  # holding (a run toward a loss may be under way)
    GRASP_LOST = "grasp_lost"  # this frame confirmed that the grasp is gone
    STALE = "stale"  # no fresh feedback: nothing decided, the last decision stands


class GraspDetector:
    """Hysteresis over fresh gripper frames; thresholds from the arm profile."""

    def __init__(self, profile: ArmProfile) -> None:
        s, g = staging_settings(profile), profile.gripper
        self.max_age_s = s.feedback_max_age_s
        # The on-band is strictly inside the off-band by the hysteresis on both edges.
        self.on_width_min = g.empty_close_width + s.width_hysteresis  # exclusive
        self.on_width_max = g.grasp_width_below  # inclusive
        self.off_width_min = g.empty_close_width  # at or below: the jaws closed on nothing
        self.off_width_max = g.grasp_width_below + s.width_hysteresis  # above: opened
        self.effort_on = s.grasp_effort_on
        self.effort_off = s.grasp_effort_off
        self.samples_on = s.samples_on
        self.samples_off = s.samples_off
        self.grasped = False
        self.run = 0  # consecutive fresh frames toward the other state
        self.last_stamp: float | None = None
        self.stale_updates = 0
        self.repeated_frames = 0

    def reset(self) -> None:
        self.grasped = False
        self.run = 0
        self.last_stamp = None

    def holds(self, fb: GripperFeedback) -> bool:
        """This frame alone says: squeezing something."""
        return (
            fb.enabled
            and self.on_width_min < fb.width_m <= self.on_width_max
            and abs(fb.effort_nm) >= self.effort_on
        )

    def released(self, fb: GripperFeedback) -> bool:
        """This frame alone says: not holding anything."""
        return (
            not fb.enabled
            or not self.off_width_min < fb.width_m <= self.off_width_max
            or abs(fb.effort_nm) < self.effort_off
        )

    def update(self, fb: GripperFeedback | None) -> GraspStatus:
        if fb is None or not fb.age_s <= self.max_age_s:  # NaN age counts as stale
            self.stale_updates += 1
            self.run = 0  # a gap in fresh feedback ends any run of consecutive frames
            return GraspStatus.STALE
        if self.last_stamp is not None and fb.stamp <= self.last_stamp + _SAME_FRAME_S:
            self.repeated_frames += 1
            return GraspStatus.GRASPED if self.grasped else GraspStatus.NO_GRASP
        self.last_stamp = fb.stamp
        if not self.grasped:
            self.run = self.run + 1 if self.holds(fb) else 0
            if self.run >= self.samples_on:
                self.grasped, self.run = True, 0
                return GraspStatus.GRASP_DETECTED
            return GraspStatus.NO_GRASP
        self.run = self.run + 1 if self.released(fb) else 0
        if self.run >= self.samples_off:
            self.grasped, self.run = False, 0
            return GraspStatus.GRASP_LOST
        return GraspStatus.GRASPED
