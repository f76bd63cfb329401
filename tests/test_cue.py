"""The policy's image transform and the cues built through it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.cue import (
    SHIFT_MAGNITUDES,
    CueConfig,
    bbox_cue,
    binary_cue,
    gaussian_cue,
    make_cue,
    shift_cue,
    spatial_shift_negatives,
    zero_cue,
)
from cueflow_rt.grounding.transform import Mode, PolicyImageTransform
from cueflow_rt.sim.render import Frame, Renderer
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene

MODES: tuple[Mode, ...] = ("letterbox", "crop", "stretch")


def test_letterbox_geometry() -> None:
    t = PolicyImageTransform(1280, 720, 224, 224, 14, "letterbox")
    assert t.resized_size == (224, 126)
    assert t.offset == (0, 49)
    assert t.grid_shape == (16, 16)
    image = np.full((720, 1280, 3), 200, dtype=np.uint8)
    out = t.apply(image)
    assert out.shape == (224, 224, 3)
    assert np.all(out[:49] == 0) and np.all(out[49 + 126 :] == 0) and np.all(out[49:175] == 200)
    # The image's corners land on the content's corners.
    corners = t.to_policy(np.array([[-0.5, -0.5], [1279.5, 719.5]]))
    np.testing.assert_allclose(corners, [[-0.5, 48.5], [223.5, 174.5]])


def test_crop_and_stretch_geometry() -> None:
    crop = PolicyImageTransform(1280, 720, 224, 224, 14, "crop")
    assert crop.resized_size == (398, 224) and crop.offset == (-87, 0)
    stretch = PolicyImageTransform(1280, 720, 224, 224, 14, "stretch")
    np.testing.assert_allclose(stretch.to_policy(np.array([[639.5, 359.5]])), [[111.5, 111.5]])
    with pytest.raises(ValueError):
        PolicyImageTransform(1280, 720, 220, 224, 14)


@pytest.fixture(scope="module")
def scene_frame() -> list[tuple[Scene, Frame]]:
    cameras = CameraSetup.from_profiles()
    renderer = Renderer(PiperKinematics.from_profile("piper"))
    frames = []
    for setting in Setting:
        for seed in range(3):
            scene = build_scene(setting, 40 + seed, Viewpoint.MOBILE_BASE, cameras)
            frame = renderer.render(scene.world, scene.third_person.camera(0), with_ids=True)
            frames.append((scene, frame))
    return frames


@pytest.mark.parametrize("mode", MODES)
def test_gaussian_peak_lands_on_the_objects_patch_in_the_policy_view(
    scene_frame: list[tuple[Scene, Frame]], mode: Mode
) -> None:
    checked = 0
    for scene, frame in scene_frame:
        t = PolicyImageTransform(1280, 720, 224, 224, 14, mode)
        mask = frame.object_mask(scene.target)
        cue = make_cue(t, mask, CueConfig("gaussian", 1.0))
        peak = np.unravel_index(int(np.argmax(cue)), cue.shape)
        # Independently: the policy's own image of the id buffer, and the object's pixels in it.
        assert frame.ids is not None
        ids_in_view = t.apply(frame.ids, interpolation=cv2.INTER_NEAREST)
        target_id = frame.names.index(scene.target) + 1
        ys, xs = np.nonzero(ids_in_view == target_id)
        assert len(xs) > 0
        # The peak's patch holds pixels of the object as the policy sees it ...
        p = t.patch_size
        r, c = int(peak[0]), int(peak[1])
        assert np.any(ids_in_view[r * p : (r + 1) * p, c * p : (c + 1) * p] == target_id)
        # ... and is the patch of the object's centroid in the policy image (up to the
        # resampling of the id image: within a pixel of the patch).
        my, mx = np.nonzero(mask)
        corners = t.to_policy(np.array([[mx.min(), my.min()], [mx.max(), my.max()]], float))
        inside = np.all(corners >= 0) and np.all(corners < [t.width, t.height])
        checked += int(inside)
        if inside:  # a crop may cut the object, and then its visible centroid moves
            cy, cx = ys.mean(), xs.mean()
            assert r * p - 1.0 <= cy + 0.5 <= (r + 1) * p + 1.0, (mode, cy, r)
            assert c * p - 1.0 <= cx + 0.5 <= (c + 1) * p + 1.0, (mode, cx, c)
        assert cue.max() == pytest.approx(1.0)
    assert checked >= 5


def test_sigma_widens_the_cue() -> None:
    t = PolicyImageTransform(1280, 720)
    narrow = gaussian_cue(t, (640.0, 360.0), 0.5)
    wide = gaussian_cue(t, (640.0, 360.0), 2.0)
    assert narrow.dtype == np.float32 and narrow.shape == (16, 16)
    assert wide.sum() > narrow.sum() * 3
    assert np.unravel_index(np.argmax(narrow), narrow.shape) == np.unravel_index(
        np.argmax(wide), wide.shape
    )
    with pytest.raises(ValueError):
        gaussian_cue(t, (0.0, 0.0), 0.0)


def test_binary_bbox_and_zero_cues() -> None:
    t = PolicyImageTransform(1280, 720)
    mask = np.zeros((720, 1280), dtype=bool)
    mask[300:420, 500:700] = True  # 200 x 120 px -> about 2.5 x 1.5 patches
    binary = binary_cue(t, mask)
    box = bbox_cue(t, (500, 300, 700, 420))
    assert set(np.unique(binary)) <= {0.0, 1.0} and set(np.unique(box)) <= {0.0, 1.0}
    assert binary.sum() >= 2
    assert np.all(box >= binary)  # the box covers at least the silhouette
    rows, cols = np.nonzero(box)
    # x 500..700 -> policy 87.4..122.4 -> patches 6..8; y 300..420 -> 101.5..122.5 -> 7..8
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (6, 8, 7, 8)
    assert np.array_equal(make_cue(t, mask, CueConfig("bbox")), box)
    assert not zero_cue(t).any() and zero_cue(t).shape == t.grid_shape
    with pytest.raises(ValueError):
        make_cue(t, np.zeros((720, 1280), dtype=bool))


def test_shift_is_a_zero_padded_translation() -> None:
    cue = np.arange(16, dtype=np.float32).reshape(4, 4)
    shifted = shift_cue(cue, 1, -2)
    assert np.array_equal(shifted[1:, :2], cue[:3, 2:])
    assert not shifted[0].any() and not shifted[:, 2:].any()


def test_spatial_shift_negatives() -> None:
    t = PolicyImageTransform(1280, 720)
    cue = gaussian_cue(t, (640.0, 400.0))
    pr, pc = np.unravel_index(int(np.argmax(cue)), cue.shape)
    negatives = spatial_shift_negatives(cue, np.random.default_rng(0), k=64)
    assert negatives.shape == (64, 16, 16) and negatives.dtype == np.float32
    seen_signs = set()
    for neg in negatives:
        nr, nc = np.unravel_index(int(np.argmax(neg)), neg.shape)
        dr, dc = int(nr - pr), int(nc - pc)
        assert abs(dr) in SHIFT_MAGNITUDES and abs(dc) in SHIFT_MAGNITUDES
        assert neg.max() == pytest.approx(1.0)  # the peak stayed on the grid
        assert np.array_equal(neg, shift_cue(cue, dr, dc))
        seen_signs.add((np.sign(dr), np.sign(dc)))
    assert len(seen_signs) == 4
    again = spatial_shift_negatives(cue, np.random.default_rng(0), k=64)
    assert np.array_equal(negatives, again)


def test_negatives_refuse_impossible_grids() -> None:
    with pytest.raises(ValueError):
        spatial_shift_negatives(np.ones((3, 3), dtype=np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError):
        spatial_shift_negatives(np.zeros((16, 16), dtype=np.float32), np.random.default_rng(0))
