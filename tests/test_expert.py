"""The scripted expert delivers the bag it is sent to, in every setting."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile
from cueflow_rt.sim.expert import ScriptedExpert, grasp_rotation
from cueflow_rt.sim.expert_eval import run_expert
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.rules import GraspRules
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


@pytest.mark.parametrize("setting", list(Setting))
def test_expert_delivers_the_target(
    setting: Setting, kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    expert = ScriptedExpert(kinematics)
    outcomes = []
    for seed in range(100, 104):
        scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
        outcome, steps = run_expert(scene, kinematics, profile, expert)
        outcomes.append(outcome)
        assert scene.target in scene.world.delivered or outcome != "success"
        assert steps < 300
    assert outcomes == ["success"] * 4


def test_expert_goes_to_any_bag_it_is_sent_to(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    # Counterfactual demonstrations: the expert delivers the other bag of the scene.
    expert = ScriptedExpert(kinematics)
    for seed in (200, 201, 202):
        scene = build_scene(Setting.I, seed, Viewpoint.TRAINING, cameras)
        other = next(b.name for b in scene.world.bags if b.name != scene.target)
        outcome, _ = run_expert(scene, kinematics, profile, expert, go_to=other)
        assert outcome == "success"
        assert scene.world.delivered == [other]


def test_grasp_orientation_meets_the_jaw_rule(
    kinematics: PiperKinematics, cameras: CameraSetup
) -> None:
    rules = GraspRules()
    scene = build_scene(Setting.III, 7, Viewpoint.TRAINING, cameras)
    for bag in scene.world.bags:
        for pitch_deg in ScriptedExpert(kinematics).config.pitches_deg:
            r = grasp_rotation(bag, np.zeros(2), np.radians(pitch_deg))
            assert np.allclose(r.T @ r, np.eye(3), atol=1e-9)
            cos = abs(float(r[:, 1] @ bag.pose.rotation[:, 0]))
            assert np.degrees(np.arccos(min(1.0, cos))) <= rules.jaw_alignment_deg


@pytest.mark.parametrize("setting", [Setting.I, Setting.III])
def test_every_waiting_pose_is_one_the_arm_profile_accepts(
    setting: Setting, kinematics: PiperKinematics, cameras: CameraSetup
) -> None:
    """The bridge refuses to move an arm that starts outside its joint margins or inside a
    keep-out box, so every jittered start pose of the sim must be legal for the profile."""
    for seed in range(150):
        q = build_scene(setting, seed, Viewpoint.TRAINING, cameras).world.arm.q
        assert kinematics.limits.within(q), (seed, q)
        assert not kinematics.keep_out_hits(q), (seed, q, kinematics.keep_out_hits(q))


@pytest.mark.parametrize("viewpoint", list(Viewpoint))
def test_the_waiting_arm_hides_no_bag_from_the_mounted_camera(
    viewpoint: Viewpoint, kinematics: PiperKinematics, cameras: CameraSetup
) -> None:
    """System 2 reads tags and colours from the first frame, where the arm is in its waiting pose:
    every bag must be as visible there as with no arm at all."""
    renderer = Renderer(kinematics)
    for seed in range(12):
        scene = build_scene(Setting.III, seed, viewpoint, cameras)
        camera = scene.third_person.camera(0)
        with_arm = renderer.render(scene.world, camera, with_ids=True)
        without = renderer.render(scene.world, camera, with_ids=True, draw_arm=False)
        for bag in scene.world.bags:
            seen = without.object_mask(bag.name)
            hidden = seen & ~with_arm.object_mask(bag.name)
            assert hidden.sum() <= 0.005 * seen.sum(), (seed, bag.name, hidden.sum(), seen.sum())
