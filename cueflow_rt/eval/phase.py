"""Steering strength per chunk from the rollout's phase, from what a deployed robot knows.

The paper's failure case 2: a constant strength keeps modulating at full force near contact and
overshoots. :class:`PhaseRule` lowers it as the gripper closes in on the cue's target, measured
on the policy's patch grid: the gripper's centre from the joint state through the arm's
kinematics (``tcp_pose``), projected into the third-person camera at its *nominal* calibrated
mount and intrinsics (the profiles; a deployed robot knows nothing of the scene's jitter), mapped
through the same policy image transform the cue was built with, and compared with the cue's peak
(the grounded target). No simulator ground truth is read, so a Phase row is not an oracle row.

:class:`ConstantRule` is the comparison (and the default: strength 1.0, today's behaviour).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.sim.camera import NEAR_PLANE_M, Camera
from cueflow_rt.sim.setup import CameraSetup
from cueflow_rt.steer.schedule import PhaseSchedule

FloatArray = npt.NDArray[np.float64]
StrengthName = Literal["constant", "phase"]
STRENGTH_NAMES: tuple[StrengthName, ...] = ("constant", "phase")

# Near and far in patches of the cue's grid (16 x 16 with BaseConfig's 64 px image and 4 px
# patches; a coarser grid makes them wider): one patch is 80 source pixels of the 1280 px wide
# ZED 2 frame, letterboxed. The bag region is
# 0.84-1.02 m deep from the nominal mount (fx 533 px), so a patch spans about 13-15 cm across
# the view: the schedule's metric 3 cm / 15 cm would be 0.1-0.25 / 0.45-1.2 patches (the low
# ends along the view's depth axis, foreshortened). 3 cm is below what the grid resolves, and
# at the grasp the TCP (on the handle) sits 0.1-1.1 patches from the cue's peak cell (the mask
# centroid's patch; measured on six setting-I scenes). So near = 1 patch (on or next to the
# target's patch: the grasp phase) and far = 4 patches (about 50 cm off across the view, still
# choosing which bag: the adapter's job, at full strength).
NEAR_PATCHES = 1.0
FAR_PATCHES = 4.0
PATCH_SCHEDULE = PhaseSchedule(near=NEAR_PATCHES, far=FAR_PATCHES)


class NoCuePeakError(CueflowError, ValueError):
    """The cue marks nothing (the zero cue, "no target"): there is no target to be near."""


class TcpKinematics(Protocol):
    def tcp_pose(self, q: npt.ArrayLike) -> FloatArray: ...


def cue_peak(cue: npt.ArrayLike) -> tuple[float, float]:
    """(col, row) patch coordinates of the cue's peak: the centroid of the cells at the maximum,
    so a flat-topped cue (binary, bbox) peaks at its middle and a Gaussian at its centre cell.
    NoCuePeakError for a cue with nothing above zero; ValueError for a non-finite or non-2-D one."""
    c = np.asarray(cue, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"a cue is (rows, cols), got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("the cue has non-finite values")
    top = float(c.max()) if c.size else 0.0
    if top <= 0.0:
        raise NoCuePeakError("the cue has no peak (the zero cue marks no target)")
    rows, cols = np.nonzero(c == top)
    return float(cols.mean()), float(rows.mean())


@dataclass(frozen=True, eq=False)
class GripperProjector:
    """The gripper centre on the policy's patch grid, from the joint state alone."""

    kinematics: TcpKinematics
    camera: Camera  # the third-person camera at its nominal mount, in the arm's base frame

    @staticmethod
    def from_profiles(arm: str = "piper", third_person: str = "zed2") -> GripperProjector:
        cameras = CameraSetup.from_profiles(third_person=third_person)
        camera = Camera(cameras.third_person, cameras.third_person_mount)
        return GripperProjector(PiperKinematics.from_profile(arm), camera)

    def pixel(self, state: npt.ArrayLike, width: int, height: int) -> FloatArray | None:
        """(x, y) source pixel of the TCP in a width x height frame; None when it is behind the
        camera (no meaningful image position)."""
        q = np.asarray(state, dtype=np.float64)[:6]  # six joints; the 7th is the gripper
        tcp = np.asarray(self.kinematics.tcp_pose(q), dtype=np.float64)[:3, 3]
        camera = self.camera
        if (camera.intrinsics.width, camera.intrinsics.height) != (width, height):
            camera = camera.with_resolution(width, height)
        pixels, depth = camera.project(tcp[None])
        if depth[0] <= NEAR_PLANE_M:
            return None
        return np.asarray(pixels[0], dtype=np.float64)

    def patch(
        self, state: npt.ArrayLike, transform: PolicyImageTransform
    ) -> tuple[float, float] | None:
        """(col, row) continuous patch coordinates of the TCP (off the grid when out of view)."""
        px = self.pixel(state, transform.source_width, transform.source_height)
        if px is None:
            return None
        col, row = transform.to_patch(px[None])[0]
        return float(col), float(row)


class StrengthRule(Protocol):
    """The steering strength of the next chunk from the state and the episode's cue."""

    def __call__(
        self, state: npt.ArrayLike, cue: npt.ArrayLike, transform: PolicyImageTransform
    ) -> float: ...


@dataclass(frozen=True)
class ConstantRule:
    strength: float = 1.0

    def __call__(
        self, state: npt.ArrayLike, cue: npt.ArrayLike, transform: PolicyImageTransform
    ) -> float:
        return self.strength


@dataclass(frozen=True, eq=False)
class PhaseRule:
    projector: GripperProjector
    schedule: PhaseSchedule = PATCH_SCHEDULE

    def __call__(
        self, state: npt.ArrayLike, cue: npt.ArrayLike, transform: PolicyImageTransform
    ) -> float:
        try:
            target = cue_peak(cue)
        except NoCuePeakError:
            # The zero cue: the adapter's residual E(h) - E(0) is zero, so the strength changes
            # nothing; full strength keeps the chunk identical to the constant rule's.
            return self.schedule.max_strength
        gripper = self.projector.patch(state, transform)
        if gripper is None:
            # Behind the camera is nowhere near a target in its view: the approach phase.
            return self.schedule.max_strength
        return self.schedule(gripper, target)


def strength_rule(name: str) -> StrengthRule:
    """The rule a method spec names (``--strength``); phase from the piper and zed2 profiles."""
    if name == "constant":
        return ConstantRule()
    if name == "phase":
        return PhaseRule(GripperProjector.from_profiles())
    raise ValueError(f"unknown strength {name!r}: one of {', '.join(STRENGTH_NAMES)}")
