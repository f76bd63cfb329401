"""Offline grounding (pixels only) and the oracle, on rendered scenes."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bench.grounding import tag_occlusion
from cueflow_rt.domain import Descriptor
from cueflow_rt.grounding.digits import find_tags, read_glyph, scan_tags
from cueflow_rt.grounding.instruction import TargetSpec
from cueflow_rt.grounding.offline import OfflineBackend
from cueflow_rt.grounding.types import Ambiguous, Grounded, NotFound
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.objects import Bag, BagSpec
from cueflow_rt.sim.oracle import OracleBackend
from cueflow_rt.sim.render import Frame, Renderer, RenderOptions
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(PiperKinematics.from_profile("piper"), RenderOptions(noise_std=2.0))


def _spec(scene: Scene) -> TargetSpec:
    s = scene.target_bag.spec
    if s.tag_value is not None:
        return TargetSpec(tag_value=s.tag_value)
    return TargetSpec(descriptor=s.descriptor.value)


def _render(renderer: Renderer, scene: Scene) -> Frame:
    return renderer.render(
        scene.world, scene.third_person.camera(0), with_ids=True, rng=np.random.default_rng(0)
    )


def _object_under(frame: Frame, mask: np.ndarray) -> str:
    assert frame.ids is not None
    oid = int(np.argmax(np.bincount(frame.ids[mask], minlength=256)))
    return frame.names[oid - 1] if 0 < oid <= len(frame.names) else f"id {oid}"


def _hidden_by_arm(renderer: Renderer, scene: Scene, frame: Frame) -> bool:
    """The arm's waiting pose can stand in front of the target: something covers part of a
    tagged target's digits, or the arm most (> 40 %) of an untagged one."""
    hidden = tag_occlusion(scene, frame)
    if hidden is not None:
        return hidden[0] + hidden[1] > 0.0
    bare = renderer.render(scene.world, frame.camera, with_ids=True, draw_arm=False)
    return bool(frame.object_mask(scene.target).sum() < 0.6 * bare.object_mask(scene.target).sum())


@pytest.mark.parametrize("setting", list(Setting))
@pytest.mark.parametrize("viewpoint", list(Viewpoint))
def test_grounds_the_instructed_bag(
    cameras: CameraSetup, renderer: Renderer, setting: Setting, viewpoint: Viewpoint
) -> None:
    backend = OfflineBackend()
    grounded = 0
    for seed in range(16):
        if grounded == 4:
            break
        scene = build_scene(setting, 100 + seed, viewpoint, cameras)
        frame = _render(renderer, scene)
        result = backend.ground(frame.rgb, _spec(scene))
        if isinstance(result, Grounded):
            assert _object_under(frame, result.target.mask) == scene.target, seed
        if _hidden_by_arm(renderer, scene, frame):
            # The waiting arm stands in front of the target: never a guess, never another bag.
            assert not isinstance(result, Ambiguous), (seed, result)
            continue
        assert isinstance(result, Grounded), (seed, result)
        truth = frame.object_mask(scene.target)
        iou = (truth & result.target.mask).sum() / (truth | result.target.mask).sum()
        assert iou > 0.8, (seed, iou)
        grounded += 1
    assert grounded == 4


def test_same_colour_twice_is_ambiguous(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.II, 3, Viewpoint.TRAINING, cameras)
    red = next(b for b in scene.world.bags if b.spec.descriptor is Descriptor.RED)
    # A second red bag far from the first one (outside the usual region, still on the table).
    twin = BagSpec("bag_red_2", Descriptor.RED)
    y = -0.3 if red.pose.position[1] > 0 else 0.3
    scene.world.bags.append(Bag(twin, Pose.from_xyz_yaw(0.55, y, 0.0, np.pi)))
    result = OfflineBackend().ground(_render(renderer, scene).rgb, TargetSpec(descriptor="red"))
    assert isinstance(result, Ambiguous)
    assert len(result.candidates) == 2


def test_absent_targets_are_not_found(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.III, 2, Viewpoint.TRAINING, cameras)
    present = {b.spec.descriptor for b in scene.world.bags}
    frame = _render(renderer, scene)
    backend = OfflineBackend()
    assert isinstance(backend.ground(frame.rgb, TargetSpec(tag_value=7)), NotFound)
    for colour in ("red", "brown", "black", "plastic"):
        if Descriptor(colour) not in present:
            result = backend.ground(frame.rgb, TargetSpec(descriptor=colour))
            assert isinstance(result, NotFound), colour
    # A colour word with no colour model (grey is the arm's colour) is not found, saying why.
    unknown = backend.ground(frame.rgb, TargetSpec(descriptor="grey"))
    assert isinstance(unknown, NotFound) and "no colour model" in unknown.reason


def _sticker(text: str, font: int, size: int = 40, scale: float = 1.0) -> np.ndarray:
    """A white sticker with dark text on a light-blue bag, drawn straight on."""
    image = np.full((size * 3, size * 3, 3), (132, 170, 214), dtype=np.uint8)
    cv2.rectangle(image, (size, size), (2 * size, 2 * size), (250, 250, 250), -1)
    (tw, th), _ = cv2.getTextSize(text, font, scale, 3)
    org = (size + (size - tw) // 2, size + (size + th) // 2)
    cv2.putText(image, text, org, font, scale, (10, 10, 10), 3, cv2.LINE_AA)
    return image


@pytest.mark.parametrize(
    "font", [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX]
)
def test_reads_every_digit(font: int) -> None:
    for digit in range(10):
        tags = find_tags(_sticker(str(digit), font))
        assert [t.value for t in tags] == [digit], (font, digit)
    assert [t.value for t in find_tags(_sticker("12", font, size=64, scale=1.0))] == [12]


def test_refuses_a_cut_digit() -> None:
    image = _sticker("2", cv2.FONT_HERSHEY_SIMPLEX)
    # Something grey covers the right half of the sticker and of the glyph.
    cv2.rectangle(image, (60, 30), (100, 100), (110, 112, 118), -1)
    assert find_tags(image) == []
    scan = scan_tags(image)
    assert scan.readings == [] and len(scan.cut_glyphs) >= 1  # the cut "2" falls in two pieces
    # Asked for its number, the backend says the digit may be behind the occluder.
    result = OfflineBackend().ground(image, TargetSpec(tag_value=2))
    assert isinstance(result, NotFound) and result.hidden_candidates >= 1, result
    assert "partly hidden" in result.reason


def test_a_whole_sticker_with_another_number_is_simply_not_found() -> None:
    result = OfflineBackend().ground(
        _sticker("3", cv2.FONT_HERSHEY_DUPLEX), TargetSpec(tag_value=2)
    )
    assert isinstance(result, NotFound) and result.hidden_candidates == 0, result
    assert "legible tags: 3" in result.reason


def test_a_blank_glyph_is_not_a_digit() -> None:
    assert read_glyph(np.zeros((20, 20), dtype=np.uint8))[0] == -1


def test_oracle_reads_the_simulator(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.III, 5, Viewpoint.TRAINING, cameras)
    frame = _render(renderer, scene)
    oracle = OracleBackend(scene.world, frame)
    assert oracle.is_oracle and not OfflineBackend().is_oracle
    result = oracle.ground(frame.rgb, _spec(scene))
    assert isinstance(result, Grounded)
    assert np.array_equal(result.target.mask, frame.object_mask(scene.target))
    assert isinstance(oracle.ground(frame.rgb, TargetSpec(descriptor="red")), NotFound)


def test_grounding_does_not_import_torch() -> None:
    code = (
        "import sys, cueflow_rt.grounding, cueflow_rt.grounding.cli; print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_two_bags_with_one_number_are_ambiguous(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.III, 9, Viewpoint.TRAINING, cameras)
    value = scene.target_bag.spec.tag_value
    assert value is not None
    twin = BagSpec("bag_order_twin", Descriptor.TAGGED, tag_value=value)
    # Far back on the right, its sticker facing the camera (the -x face looks towards -x).
    scene.world.bags.append(Bag(twin, Pose.from_xyz_yaw(0.56, -0.3, 0.0, -0.3)))
    result = OfflineBackend().ground(_render(renderer, scene).rgb, TargetSpec(tag_value=value))
    assert isinstance(result, Ambiguous), result
    assert len(result.candidates) == 2


@pytest.mark.parametrize("setting", list(Setting))
def test_grounds_under_another_light(cameras: CameraSetup, setting: Setting) -> None:
    # Light from the right front instead of behind the camera, a little dimmer: the thresholds
    # are not tuned to one light. (Much dimmer light does defeat them: see docs/grounding.md.)
    dim = Renderer(
        PiperKinematics.from_profile("piper"),
        RenderOptions(light_direction=(0.3, -0.9, 0.6), ambient=0.6, gain=0.9, noise_std=2.0),
    )
    grounded = 0
    for seed in range(10):
        if grounded == 3:
            break
        scene = build_scene(setting, 300 + seed, Viewpoint.TRAINING, cameras)
        frame = _render(dim, scene)
        result = OfflineBackend().ground(frame.rgb, _spec(scene))
        if isinstance(result, Grounded):
            assert _object_under(frame, result.target.mask) == scene.target, seed
        if _hidden_by_arm(dim, scene, frame):
            assert not isinstance(result, Ambiguous), (seed, result)
            continue
        assert isinstance(result, Grounded), (seed, result)
        grounded += 1
    assert grounded == 3


def test_two_stickers_joined_by_a_light_occluder_read_as_two_numbers() -> None:
    left, right = _sticker("2", cv2.FONT_HERSHEY_DUPLEX), _sticker("1", cv2.FONT_HERSHEY_DUPLEX)
    image = np.concatenate([left, right], axis=1)
    # A light-grey bar (it passes the paper test) joins the two stickers' paper.
    cv2.rectangle(image, (70, 75), (170, 80), (205, 205, 208), -1)
    assert sorted(t.value for t in find_tags(image)) == [1, 2]
