"""The workspace crop in the simulator: derived from the scene generator and the training camera,
holding every object a scene places, rendered directly exactly as the cut of the full frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.sim.camera import Camera
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.render import Frame, Renderer, render_policy_view
from cueflow_rt.sim.scene import Setting, Viewpoint, wrist_camera
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.workspace import (
    WORKSPACE_ROI,
    derive_workspace_roi,
    padding_fraction,
    pixels_per_span,
    workspace_corners,
)


@pytest.fixture(scope="module")
def renderer(kinematics: PiperKinematics) -> Renderer:
    return Renderer(kinematics)


def _training_camera(cameras: CameraSetup) -> Camera:
    return Camera(cameras.third_person, cameras.third_person_mount)


def test_the_recorded_roi_is_the_one_the_scene_and_camera_give(cameras: CameraSetup) -> None:
    assert derive_workspace_roi(_training_camera(cameras)) == WORKSPACE_ROI
    # It is a valid policy crop for the shipped 64 px, 4 px-patch base.
    BaseConfig(third_person_roi=WORKSPACE_ROI).image_transform(1280, 720)


def test_the_workspace_projects_inside_the_roi_with_margin(cameras: CameraSetup) -> None:
    pixels, _ = _training_camera(cameras).project(workspace_corners())
    x, y, w, h = WORKSPACE_ROI
    assert (pixels[:, 0] >= x + 20).all() and (pixels[:, 0] <= x + w - 20).all()
    assert (pixels[:, 1] >= y + 20).all() and (pixels[:, 1] <= y + h - 20).all()


@pytest.mark.parametrize(("setting", "seed"), [(Setting.I, 3), (Setting.III, 11)])
def test_every_bag_and_the_crate_stay_inside_the_crop(
    cameras: CameraSetup, renderer: Renderer, setting: Setting, seed: int
) -> None:
    scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
    frame = renderer.render(
        scene.world, scene.third_person.camera(0), with_ids=True, draw_arm=False
    )
    assert frame.ids is not None
    x, y, w, h = WORKSPACE_ROI
    outside = frame.ids.copy()
    outside[y : y + h, x : x + w] = 0
    for bag in scene.world.bags:
        assert frame.object_mask(bag.name).any()
        assert not (outside == frame.names.index(bag.name) + 1).any(), bag.name


def _centroid(frame_ids: np.ndarray, oid: int) -> np.ndarray:
    ys, xs = np.nonzero(frame_ids == oid)
    return np.array([xs.mean(), ys.mean()])


def _check_direct_equals_transformed(
    renderer: Renderer, scene_world: object, camera: Camera, t: PolicyImageTransform, oid: int
) -> None:
    direct: Frame = render_policy_view(renderer, scene_world, camera, t, with_ids=True)  # type: ignore[arg-type]
    full = renderer.render(scene_world, camera, with_ids=True)  # type: ignore[arg-type]
    assert direct.ids is not None and full.ids is not None
    cut = t.apply(full.ids, interpolation=cv2.INTER_NEAREST)
    assert direct.rgb.shape == (t.height, t.width, 3)
    assert np.mean(direct.ids == cut) > 0.95
    # Within a pixel: the object's centre in the direct render and its full-resolution centre
    # mapped through the transform (the nearest-neighbour cut of the ids is itself biased by
    # half a pixel, for the letterbox too, so it is not the reference for the centre).
    exact = t.to_policy(_centroid(full.ids, oid)[None])[0]
    assert np.linalg.norm(_centroid(direct.ids, oid) - exact) < 1.0
    diff = np.abs(direct.rgb.astype(int) - t.apply(full.rgb).astype(int))
    assert np.median(diff) <= 2


def test_the_cropped_third_person_view_renders_as_the_cut_full_frame(
    cameras: CameraSetup, renderer: Renderer
) -> None:
    scene = build_scene(Setting.III, 2, Viewpoint.TRAINING, cameras)
    t = BaseConfig(third_person_roi=WORKSPACE_ROI).image_transform(1280, 720)
    target = scene.world.object_names().index(scene.target) + 1
    _check_direct_equals_transformed(renderer, scene.world, scene.third_person.camera(0), t, target)


def test_the_cropped_wrist_view_renders_as_the_cut_full_frame(
    cameras: CameraSetup, renderer: Renderer, kinematics: PiperKinematics
) -> None:
    scene = build_scene(Setting.I, 4, Viewpoint.TRAINING, cameras)
    # The gripper above a bag, as at the pre-grasp pose (the wrist camera's close view).
    q = np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0])
    scene.world.arm.q = q
    tcp = kinematics.tcp_pose(q)
    bag = scene.world.bags[0]
    bag.pose = Pose.from_xyz_yaw(
        tcp[0, 3] + 0.02, tcp[1, 3], tcp[2, 3] - bag.spec.size[2] - 0.10, 0.0
    )
    camera = wrist_camera(scene, kinematics.flange_pose(q))
    t = BaseConfig(wrist_fit="crop").image_transform(640, 480, "wrist")
    oid = scene.world.object_names().index(bag.name) + 1
    _check_direct_equals_transformed(renderer, scene.world, camera, t, oid)


def test_the_crop_gives_the_bags_more_pixels_and_no_padding(cameras: CameraSetup) -> None:
    camera = _training_camera(cameras)
    handles = np.array([(x, y, 0.135) for x in (0.25, 0.36, 0.47) for y in (-0.24, -0.05, 0.14)])
    letterbox = BaseConfig().image_transform(1280, 720)
    crop = BaseConfig(third_person_roi=WORKSPACE_ROI).image_transform(1280, 720)
    before = pixels_per_span(camera, letterbox, handles)
    after = pixels_per_span(camera, crop, handles)
    # Both are isotropic scalings of one projection: 1280 px wide before, 672 px after.
    np.testing.assert_allclose(after, before * 1280 / WORKSPACE_ROI[2])
    assert before.max() < 1.0 < 1.5 < after.min()
    assert padding_fraction(letterbox) == pytest.approx(1 - 36 / 64)
    assert padding_fraction(crop) == 0.0


def test_a_cropped_corpus_records_its_views_and_remakes_its_cues_through_them(
    tmp_path: Path,
) -> None:
    from cueflow_rt.grounding.cue import CueConfig, make_cue
    from cueflow_rt.policy.errors import ViewConfigError
    from cueflow_rt.sim.corpora import write_corpus
    from cueflow_rt.sim.dataset import DemoDataset, JoinedDemoDataset, load_episode

    cropped, plain = tmp_path / "cropped", tmp_path / "plain"
    write_corpus("finetune", cropped, 1, progress=False, third_person_roi=WORKSPACE_ROI,
                 wrist_fit="crop")  # fmt: skip
    data = DemoDataset(cropped, cue_format="binary")
    assert data.view_options == {"third_person_roi": list(WORKSPACE_ROI), "wrist_fit": "crop"}
    mask = load_episode(cropped, 0)["target_mask"]
    policy = BaseConfig(third_person_roi=WORKSPACE_ROI, wrist_fit="crop")
    want = make_cue(policy.image_transform(1280, 720), mask, CueConfig(format="binary"))
    np.testing.assert_array_equal(data[0]["cue"], want)
    letterboxed = make_cue(BaseConfig().image_transform(1280, 720), mask, CueConfig("binary"))
    assert not np.array_equal(want, letterboxed)
    # Corpora of other views do not train one policy together.
    write_corpus("finetune", plain, 1, progress=False)
    assert DemoDataset(plain).view_options["third_person_roi"] is None
    with pytest.raises(ViewConfigError, match="different views"):
        JoinedDemoDataset([DemoDataset(cropped), DemoDataset(plain)])
