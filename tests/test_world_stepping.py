"""Fast stepping of the sim world: deterministic, on the action clock, rules applied."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile
from cueflow_rt.sim.expert import ScriptedExpert
from cueflow_rt.sim.rules import GraspRules, Outcome
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld


def _rollout(seed: int, kin: PiperKinematics, profile: ArmProfile, cams: CameraSetup) -> np.ndarray:
    scene = build_scene(Setting.II, seed, Viewpoint.TRAINING, cams)
    world = SimWorld(scene, kin, profile)
    expert = ScriptedExpert(kin)
    expert.reset(scene.world, scene.target)
    states = []
    for _ in range(40):
        world.step(expert.act(world.arm_position))
        states.append(world.arm_position)
    return np.array(states)


def test_stepping_is_deterministic_from_a_seed(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    a = _rollout(3, kinematics, profile, cameras)
    b = _rollout(3, kinematics, profile, cameras)
    c = _rollout(4, kinematics, profile, cameras)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_steps_follow_the_action_clock(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, cameras)
    world = SimWorld(scene, kinematics, profile)
    hold = world.arm_position
    for _ in range(15):
        result = world.step(hold)
    # 15 action steps at 15 Hz are 200 ticks of 5 ms: one second, no drift.
    assert result.step == 15
    assert result.time_s == pytest.approx(1.0, abs=1e-9)


def test_the_arm_moves_within_the_smoother_limits(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    scene = build_scene(Setting.I, 1, Viewpoint.TRAINING, cameras)
    world = SimWorld(scene, kinematics, profile)
    start = world.arm_position
    far = start + np.array([1.0, 0.5, -0.5, 0.5, 0.3, 1.0, -0.05])
    world.step(far)
    moved = np.abs(world.arm_position - start)
    # One action step is 1/15 s: the joints (1.0-1.5 rad/s) cannot get far toward the target.
    assert np.all(moved[:3] <= 1.0 / 15 + 1e-9)
    assert np.any(moved[:6] > 0.0)


def test_holding_still_runs_out_of_time(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    scene = build_scene(Setting.I, 2, Viewpoint.TRAINING, cameras)
    world = SimWorld(scene, kinematics, profile, rules=GraspRules(time_limit_s=1.0))
    hold = world.arm_position
    outcomes = [world.step(hold).outcome for _ in range(20)]
    assert outcomes[14] is Outcome.RUNNING  # exactly 1.0 s is still within the limit
    assert outcomes[-1] is Outcome.TIMEOUT


def test_grasping_another_bag_fails(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    scene = build_scene(Setting.I, 5, Viewpoint.TRAINING, cameras)
    other = next(b.name for b in scene.world.bags if b.name != scene.target)
    world = SimWorld(scene, kinematics, profile)  # judged against the instructed target
    expert = ScriptedExpert(kinematics)
    expert.reset(scene.world, other)
    for _ in range(400):
        if world.step(expert.act(world.arm_position)).done:
            break
    assert world.outcome is Outcome.WRONG_BAG
    assert any(f"grasp {other}" in e for e in world.judge.events)


def test_external_arm_state_drives_the_same_rules(
    kinematics: PiperKinematics, profile: ArmProfile, cameras: CameraSetup
) -> None:
    # The real-time mode sets the arm from emulator feedback instead of stepping the smoother.
    scene = build_scene(Setting.I, 6, Viewpoint.TRAINING, cameras)
    fast = SimWorld(scene, kinematics, profile)
    expert = ScriptedExpert(kinematics)
    expert.reset(scene.world, scene.target)
    replay = build_scene(Setting.I, 6, Viewpoint.TRAINING, cameras)
    driven = SimWorld(replay, kinematics, profile)
    for _ in range(400):
        result = fast.step(expert.act(fast.arm_position))
        p = fast.arm_position
        driven.apply_arm_state(p[:6], float(p[6]), result.time_s)
        if result.done:
            break
    assert fast.outcome is Outcome.SUCCESS
    assert driven.outcome is Outcome.SUCCESS
