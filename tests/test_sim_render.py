"""The sim's scenes and cameras: projection, determinism, settings, viewpoints, occlusion."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.domain import Descriptor
from cueflow_rt.sim.camera import Camera, Intrinsics
from cueflow_rt.sim.geometry import Pose, look_at
from cueflow_rt.sim.render import ARM_ID, Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint, wrist_camera
from cueflow_rt.sim.setup import CameraSetup, build_scene


def test_projection_matches_opencv() -> None:
    k = Intrinsics(1280, 720, 533.0, 533.6, 659.0, 365.0)
    cam = Camera(k, look_at(np.array([-0.4, 0.1, 0.6]), np.array([0.4, 0.0, 0.0])))
    points = np.random.default_rng(0).uniform([0.2, -0.3, 0.0], [0.6, 0.3, 0.2], (20, 3))
    pixels, depth = cam.project(points)
    r_wc = cam.pose.rotation.T  # world -> camera
    t_wc = -r_wc @ cam.pose.position
    expected, _ = cv2.projectPoints(points, cv2.Rodrigues(r_wc)[0], t_wc, k.matrix(), None)
    assert np.all(depth > 0)
    np.testing.assert_allclose(pixels, expected.reshape(-1, 2), atol=1e-6)


def test_scaled_intrinsics_follow_the_resize_convention() -> None:
    k = Intrinsics(1280, 720, 533.0, 533.6, 659.0, 365.0)
    small = k.scaled_to(224, 126)
    cam = Camera(k, Pose.identity())
    cam_small = Camera(small, Pose.identity())
    p = np.array([[0.1, -0.05, 1.0], [-0.3, 0.2, 2.0]])
    full, _ = cam.project(p)
    scaled, _ = cam_small.project(p)
    sx, sy = 224 / 1280, 126 / 720
    np.testing.assert_allclose(scaled[:, 0], (full[:, 0] + 0.5) * sx - 0.5)
    np.testing.assert_allclose(scaled[:, 1], (full[:, 1] + 0.5) * sy - 0.5)


def test_intrinsics_come_from_the_profiles(cameras: CameraSetup) -> None:
    assert (cameras.third_person.width, cameras.third_person.height) == (1280, 720)
    assert cameras.third_person.fx == pytest.approx(533.0)
    assert (cameras.wrist.width, cameras.wrist.height) == (640, 480)


def test_scenes_are_deterministic_and_vary(cameras: CameraSetup, renderer: Renderer) -> None:
    a = build_scene(Setting.II, 4, Viewpoint.TRAINING, cameras)
    b = build_scene(Setting.II, 4, Viewpoint.TRAINING, cameras)
    c = build_scene(Setting.II, 5, Viewpoint.TRAINING, cameras)
    fa = renderer.render(a.world, a.third_person.camera(0))
    fb = renderer.render(b.world, b.third_person.camera(0))
    fc = renderer.render(c.world, c.third_person.camera(0))
    assert np.array_equal(fa.rgb, fb.rgb)
    assert not np.array_equal(fa.rgb, fc.rgb)
    assert not np.allclose(a.world.bags[0].pose.position, c.world.bags[0].pose.position)


@pytest.mark.parametrize("setting", list(Setting))
def test_settings_hold_their_objects(cameras: CameraSetup, setting: Setting) -> None:
    for seed in range(12):
        scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
        kinds = [b.spec.descriptor for b in scene.world.bags]
        target = scene.target_bag.spec
        if setting is Setting.I:
            assert {Descriptor.BLACK, Descriptor.PLASTIC} <= set(kinds)
            assert target.descriptor in (Descriptor.BLACK, Descriptor.PLASTIC)
        elif setting is Setting.II:
            assert {Descriptor.RED, Descriptor.BROWN} <= set(kinds)
            assert target.descriptor in (Descriptor.RED, Descriptor.BROWN)
        else:
            tags = [b.spec.tag_value for b in scene.world.bags if b.spec.tag_value is not None]
            assert len(tags) >= 2 and len(set(tags)) == len(tags)
            assert target.tag_value in (1, 2, 3)
        # No two bags share a descriptor (tags differ by value), so every target is unique.
        names = [b.name for b in scene.world.bags]
        assert len(names) == len(set(names))


def test_every_bag_is_in_view_and_recognisable(cameras: CameraSetup, renderer: Renderer) -> None:
    for setting in Setting:
        for seed in range(5):
            scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
            frame = renderer.render(scene.world, scene.third_person.camera(0), with_ids=True)
            assert frame.rgb.shape == (720, 1280, 3)
            assert frame.object_mask(scene.target).sum() > 500


def test_mobile_base_moves_and_shakes_the_camera(cameras: CameraSetup) -> None:
    train = build_scene(Setting.I, 2, Viewpoint.TRAINING, cameras)
    mobile = build_scene(Setting.I, 2, Viewpoint.MOBILE_BASE, cameras)
    # Same world, other viewpoint.
    assert np.allclose(train.world.bags[0].pose.position, mobile.world.bags[0].pose.position)
    shift = np.linalg.norm(train.third_person.pose.position - mobile.third_person.pose.position)
    assert shift > 0.05
    c0, c1 = mobile.third_person.camera(0), mobile.third_person.camera(1)
    assert not np.allclose(c0.pose.position, c1.pose.position)  # vibration per frame
    assert np.allclose(
        train.third_person.camera(0).pose.position, train.third_person.camera(9).pose.position
    )


def test_arm_can_hide_a_bag(
    cameras: CameraSetup, renderer: Renderer, kinematics: PiperKinematics
) -> None:
    scene = build_scene(Setting.II, 1, Viewpoint.TRAINING, cameras)
    camera = scene.third_person.camera(0).with_resolution(320, 180)
    bag = scene.target_bag
    alone = renderer.render(scene.world, camera, with_ids=True, draw_arm=False)
    n_alone = alone.object_mask(bag.name).sum()
    bearing = float(np.arctan2(bag.pose.position[1], bag.pose.position[0]))
    rng = np.random.default_rng(0)
    hidden = 0.0
    for _ in range(300):
        scene.world.arm.q = rng.uniform(
            [bearing - 0.3, 0.3, -2.2, -0.8, -1.0, -1.5], [bearing + 0.3, 1.8, -0.4, 0.8, 1.2, 1.5]
        )
        frame = renderer.render(scene.world, camera, with_ids=True)
        hidden = 1 - frame.object_mask(bag.name).sum() / n_alone
        if hidden > 0.2:
            assert frame.ids is not None
            # Where the bag was and no longer is, the arm is.
            lost = alone.object_mask(bag.name) & ~frame.object_mask(bag.name)
            assert np.mean(frame.ids[lost] == ARM_ID) > 0.9
            break
    assert hidden > 0.2


def test_wrist_camera_sees_a_bag_up_close(
    cameras: CameraSetup, renderer: Renderer, kinematics: PiperKinematics
) -> None:
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, cameras)
    q = np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0])
    scene.world.arm.q = q
    tcp = kinematics.tcp_pose(q)
    bag = scene.world.bags[0]
    # Stand the bag right under the gripper so its top is at the fingertips (faces cross the
    # camera's near plane and must be clipped, not dropped or wrapped).
    bag.pose = Pose.from_xyz_yaw(
        tcp[0, 3] + 0.02, tcp[1, 3], tcp[2, 3] - bag.spec.size[2] - 0.02, 0.0
    )
    camera = wrist_camera(scene, kinematics.flange_pose(q))
    frame = renderer.render(scene.world, camera, with_ids=True)
    assert frame.rgb.shape == (480, 640, 3)
    assert frame.object_mask(bag.name).mean() > 0.1


def test_policy_view_matches_the_transformed_full_frame(
    cameras: CameraSetup, renderer: Renderer
) -> None:
    from cueflow_rt.grounding.transform import Mode, PolicyImageTransform
    from cueflow_rt.sim.render import render_policy_view

    scene = build_scene(Setting.III, 2, Viewpoint.TRAINING, cameras)
    camera = scene.third_person.camera(0)
    modes: tuple[Mode, ...] = ("letterbox", "crop", "stretch")
    for mode in modes:
        t = PolicyImageTransform(1280, 720, 224, 224, 14, mode)
        direct = render_policy_view(renderer, scene.world, camera, t, with_ids=True)
        full = renderer.render(scene.world, camera, with_ids=True)
        assert direct.rgb.shape == (224, 224, 3) and direct.ids is not None and full.ids is not None
        resized = t.apply(full.ids, interpolation=cv2.INTER_NEAREST)
        # Same geometry: the id images agree except along edges.
        assert np.mean(direct.ids == resized) > 0.97, mode
        diff = np.abs(direct.rgb.astype(int) - t.apply(full.rgb).astype(int))
        assert np.median(diff) <= 2, mode


def test_moving_the_target_moves_its_pixels(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.II, 8, Viewpoint.TRAINING, cameras)
    camera = scene.third_person.camera(0)
    before = renderer.render(scene.world, camera, with_ids=True).object_mask(scene.target)
    bag = scene.target_bag
    x, y = bag.pose.position[:2]
    scene.world.move_object(scene.target, Pose.from_xyz_yaw(float(x), float(y) + 0.12, 0.0, 0.0))
    after = renderer.render(scene.world, camera, with_ids=True).object_mask(scene.target)
    assert after.sum() > 500 and (before & after).sum() < 0.5 * after.sum()
    scene.world.attached_bag = scene.target
    with pytest.raises(ValueError):
        scene.world.move_object(scene.target, bag.pose)
    with pytest.raises(KeyError):
        scene.world.move_object("no such bag", bag.pose)


def test_frames_to_video(tmp_path: Path, cameras: CameraSetup, renderer: Renderer) -> None:
    from cueflow_rt.sim.video import write_video

    scene = build_scene(Setting.I, 1, Viewpoint.MOBILE_BASE, cameras)
    frames = [renderer.render(scene.world, scene.third_person.camera(i)).rgb for i in range(5)]
    path = tmp_path / "clip.mp4"
    assert write_video(path, frames) == 5
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    capture.release()
