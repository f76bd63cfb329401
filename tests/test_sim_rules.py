"""Grasp, release and success rules."""

from __future__ import annotations

import numpy as np

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.sim.geometry import Array, Pose
from cueflow_rt.sim.objects import Bag
from cueflow_rt.sim.rules import EpisodeJudge, GraspRules, Outcome
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene

UP = np.array([0.0, 0.0, 1.0])


def _tangent(point: Array) -> Array:
    radial = np.array([point[0], point[1], 0.0]) / np.hypot(point[0], point[1])
    return np.array([-radial[1], radial[0], 0.0])


def _scene(seed: int = 3) -> Scene:
    scene = build_scene(Setting.II, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # Turn every bag so its handle runs towards the arm: then the gripper, coming down 40 degrees
    # from vertical along that line (the PiPER cannot point straight down this low), straddles
    # the handle's thin side.
    for bag in scene.world.bags:
        t = _tangent(bag.pose.position)
        x, y = bag.pose.position[:2]
        bag.pose = Pose.from_xyz_yaw(float(x), float(y), 0.0, float(np.arctan2(t[1], t[0])))
    return scene


def _approach(point: Array, jaw_axis: Array) -> Array:
    radial = np.array([point[0], point[1], 0.0]) / np.hypot(point[0], point[1])
    tilt = np.radians(40.0)
    z = np.cos(tilt) * np.array([0.0, 0.0, -1.0]) + np.sin(tilt) * radial
    y = jaw_axis - (jaw_axis @ z) * z
    y /= np.linalg.norm(y)
    return Pose(np.stack([np.cross(y, z), y, z], axis=1), np.asarray(point)).matrix()


def _move(scene: Scene, kinematics: PiperKinematics, point: Array, jaw_axis: Array) -> None:
    ik = kinematics.ik(_approach(point, jaw_axis), scene.world.arm.q)
    assert ik.converged and ik.position_error < 1e-3
    scene.world.arm.q = ik.q
    scene.world.time_s += 1.0


def _grasp_point(bag: Bag) -> Array:
    return np.asarray(bag.pose.apply(bag.spec.grasp_point_local[None])[0])


def _pick_and_place(
    scene: Scene, kinematics: PiperKinematics, judge: EpisodeJudge, bag: Bag
) -> None:
    world = scene.world
    jaw = bag.pose.rotation[:, 0]
    world.arm.gripper_opening = 0.06
    _move(scene, kinematics, _grasp_point(bag) + 0.08 * UP, _tangent(_grasp_point(bag)))
    judge.step(world, kinematics)
    _move(scene, kinematics, _grasp_point(bag), jaw)
    judge.step(world, kinematics)
    world.arm.gripper_opening = 0.01
    judge.step(world, kinematics)
    assert world.attached_bag == bag.name
    above_box = world.drop_box.pose.position + 0.25 * UP
    _move(scene, kinematics, above_box, _tangent(above_box))
    judge.step(world, kinematics)
    # The held bag travels with the gripper.
    assert np.linalg.norm(_grasp_point(bag) - kinematics.tcp_pose(world.arm.q)[:3, 3]) < 1e-6
    world.arm.gripper_opening = 0.06
    judge.step(world, kinematics)
    assert world.attached_bag is None


def test_delivering_the_target_succeeds(kinematics: PiperKinematics) -> None:
    scene = _scene()
    judge = EpisodeJudge(scene.target)
    _pick_and_place(scene, kinematics, judge, scene.target_bag)
    assert judge.outcome is Outcome.SUCCESS
    assert scene.target in scene.world.delivered
    assert scene.world.drop_box.contains(scene.target_bag.pose.position)


def test_picking_another_bag_fails(kinematics: PiperKinematics) -> None:
    scene = _scene()
    other = next(b for b in scene.world.bags if b.name != scene.target)
    judge = EpisodeJudge(scene.target)
    _pick_and_place(scene, kinematics, judge, other)
    assert judge.outcome is Outcome.WRONG_BAG
    # Delivering the right one afterwards does not undo the failure.
    _pick_and_place(scene, kinematics, judge, scene.target_bag)
    assert judge.outcome is Outcome.WRONG_BAG


def test_taking_a_delivered_bag_out_again_fails(kinematics: PiperKinematics) -> None:
    scene = _scene()
    judge = EpisodeJudge("nothing in particular")
    bag = scene.target_bag
    _pick_and_place(scene, kinematics, judge, bag)
    judge.outcome = Outcome.RUNNING  # look only at the second pick
    judge.target = bag.name
    _pick_and_place(scene, kinematics, judge, bag)
    assert Outcome.REPICKED.value in " ".join(judge.events)


def test_closing_beside_the_handle_grasps_nothing(kinematics: PiperKinematics) -> None:
    scene = _scene()
    bag = scene.target_bag
    judge = EpisodeJudge(scene.target)
    scene.world.arm.gripper_opening = 0.06
    _move(scene, kinematics, _grasp_point(bag) + 0.06 * UP, _tangent(_grasp_point(bag)))
    judge.step(scene.world, kinematics)
    scene.world.arm.gripper_opening = 0.0
    judge.step(scene.world, kinematics)
    assert scene.world.attached_bag is None
    # With the jaws along the handle's long side they cannot close around it either.
    scene.world.arm.gripper_opening = 0.06
    radial = np.array([*bag.pose.position[:2], 0.0]) / np.hypot(*bag.pose.position[:2])
    _move(scene, kinematics, _grasp_point(bag), radial + 0.8 * UP)
    judge.step(scene.world, kinematics)
    scene.world.arm.gripper_opening = 0.0
    judge.step(scene.world, kinematics)
    assert scene.world.attached_bag is None


def test_time_limit(kinematics: PiperKinematics) -> None:
    scene = _scene()
    judge = EpisodeJudge(scene.target, GraspRules(time_limit_s=5.0))
    scene.world.time_s = 6.0
    assert judge.step(scene.world, kinematics) is Outcome.TIMEOUT
