"""The benchmark's task: one simulated scene's first frame, its instruction, the policy's view."""

from __future__ import annotations

import numpy as np


def scene_first_frame() -> tuple[np.ndarray, str]:
    """The full-resolution first frame of a scene and an instruction for it."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.sim.render import Renderer
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    # Setting I (a colour word): the simplest grounding, so the benchmark does not depend on
    # tag reading; what System 2 costs is timed as a component either way.
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0)
    )
    return frame.rgb, f"give me the {scene.target_bag.spec.descriptor.value} bag"


def policy_view(rgb: np.ndarray, image_size: int) -> np.ndarray:
    """The policy's view of a full-resolution frame."""
    from cueflow_rt.policy.config import BaseConfig

    transform = BaseConfig(image_size=image_size).image_transform(rgb.shape[1], rgb.shape[0])
    return transform.apply(rgb)
