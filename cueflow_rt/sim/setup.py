"""The sim's cameras from the hardware profiles, and a scene builder that uses them."""

from __future__ import annotations

from dataclasses import dataclass

from cueflow_rt.config import CameraProfile, load_camera_profile
from cueflow_rt.sim.camera import Intrinsics
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.scene import Scene, SceneConfig, Setting, Viewpoint, make_scene, mount_pose


@dataclass(frozen=True, eq=False)
class CameraSetup:
    """Intrinsics and mounts of the third-person camera (in the arm's base frame) and of the
    wrist camera (in the flange frame, link6)."""

    third_person: Intrinsics
    third_person_mount: Pose
    wrist: Intrinsics
    wrist_mount: Pose

    @staticmethod
    def from_profiles(third_person: str = "zed2", wrist: str = "d435i") -> CameraSetup:
        tp, wp = load_camera_profile(third_person), load_camera_profile(wrist)
        _check_parent(tp, "base_link")
        _check_parent(wp, "link6")
        return CameraSetup(
            Intrinsics.from_profile(tp),
            mount_pose(tp.mount.xyz, tp.mount.rpy),
            Intrinsics.from_profile(wp),
            mount_pose(wp.mount.xyz, wp.mount.rpy),
        )


def _check_parent(profile: CameraProfile, expected: str) -> None:
    if profile.mount.parent != expected:
        raise ValueError(
            f"camera {profile.name}: the sim mounts it on {expected!r}, "
            f"the profile says {profile.mount.parent!r}"
        )


def build_scene(
    setting: Setting,
    seed: int,
    viewpoint: Viewpoint,
    cameras: CameraSetup,
    config: SceneConfig | None = None,
) -> Scene:
    return make_scene(
        setting,
        seed,
        viewpoint,
        third_person=cameras.third_person,
        third_person_mount=cameras.third_person_mount,
        wrist=cameras.wrist,
        wrist_mount=cameras.wrist_mount,
        config=config,
    )
