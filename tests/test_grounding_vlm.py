"""The VLM + segmenter backend's decode path, with canned model replies (no weights here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.instruction import TargetSpec
from cueflow_rt.grounding.types import Ambiguous, Grounded, NotFound, RgbImage
from cueflow_rt.grounding.vlm import (
    GrabCutSegmenter,
    Qwen3VlGenerator,
    VlmBackend,
    grounding_prompt,
    parse_boxes,
)
from cueflow_rt.sim.render import Frame, Renderer
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


class Canned:
    """Stands in for the model: returns a fixed reply and records the prompt."""

    def __init__(self, reply: str) -> None:
        self.reply = reply
        self.prompts: list[str] = []

    def generate(self, image: RgbImage, prompt: str) -> str:
        self.prompts.append(prompt)
        return self.reply


def test_parse_conventions() -> None:
    reply = '```json\n[{"bbox_2d": [100, 200, 300, 400], "label": "red bag"}]\n```'
    (box,) = parse_boxes(reply, (1280, 720))
    assert box.box == pytest.approx((128.0, 144.0, 384.0, 288.0)) and box.label == "red bag"
    # Qwen2.5-VL: pixels of the resized input (1288x728 for a 1280x720 image).
    (b25,) = parse_boxes(
        '[{"bbox_2d": [644, 364, 966, 546]}]', (1280, 720), "absolute_resized", (1288, 728)
    )
    assert b25.box == pytest.approx((640.0, 360.0, 960.0, 540.0))
    with pytest.raises(ValueError):
        parse_boxes("[]", (1280, 720), "absolute_resized")


def test_parse_repairs_what_models_emit() -> None:
    # One object instead of a list; swapped corners; out of range; a reply cut mid-list.
    (single,) = parse_boxes('{"bbox_2d": [300, 400, 100, 200]}', (1000, 1000))
    assert single.box == (100.0, 200.0, 300.0, 400.0)
    (clipped,) = parse_boxes('[{"bbox_2d": [-5, 900, 500, 1100]}]', (1000, 1000))
    assert clipped.box == (0.0, 900.0, 500.0, 1000.0)
    cut = '```json\n[{"bbox_2d": [10, 10, 50, 50], "label": "a"}, {"bbox_2d": [60, 60, 90, 90]}, {"bbox'
    assert len(parse_boxes(cut, (1000, 1000))) == 2
    assert parse_boxes("I cannot see any bag.", (1000, 1000)) == []
    assert parse_boxes('[{"bbox_2d": [10, 10, 10.5, 50]}]', (1000, 1000)) == []


@pytest.fixture(scope="module")
def scene_frame() -> tuple[Scene, Frame]:
    scene = build_scene(Setting.II, 21, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # The bags alone (the arm's waiting pose can stand in front of them): these tests are
    # about the decode path, not occlusion.
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0), with_ids=True, draw_arm=False
    )
    return scene, frame


def _reply_for(frame: Frame, names: list[str], pad: int = 6) -> str:
    items = []
    for name in names:
        ys, xs = np.nonzero(frame.object_mask(name))
        x0, y0 = (xs.min() - pad) / 1280 * 1000, (ys.min() - pad) / 720 * 1000
        x1, y1 = (xs.max() + pad) / 1280 * 1000, (ys.max() + pad) / 720 * 1000
        items.append(f'{{"bbox_2d": [{x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f}], "label": "{name}"}}')
    return "```json\n[" + ", ".join(items) + "]\n```"


def test_canned_reply_through_the_decode_path(scene_frame: tuple[Scene, Frame]) -> None:
    scene, frame = scene_frame
    target = TargetSpec(descriptor=scene.target_bag.spec.descriptor.value)
    model = Canned(_reply_for(frame, [scene.target]))
    result = VlmBackend(model, GrabCutSegmenter()).ground(frame.rgb, target)
    assert model.prompts == [grounding_prompt(target)]
    assert target.phrase() in model.prompts[0]
    assert isinstance(result, Grounded)
    truth = frame.object_mask(scene.target)
    iou = (truth & result.target.mask).sum() / (truth | result.target.mask).sum()
    assert iou > 0.8
    ys, xs = np.nonzero(truth)
    x0, y0, x1, y1 = result.target.box
    assert abs(x0 - xs.min()) <= 8 and abs(y0 - ys.min()) <= 8
    assert abs(x1 - xs.max() - 1) <= 8 and abs(y1 - ys.max() - 1) <= 8


def test_several_none_and_duplicates(scene_frame: tuple[Scene, Frame]) -> None:
    scene, frame = scene_frame
    target = TargetSpec(descriptor="red")
    two = [b.name for b in scene.world.bags][:2]
    several = VlmBackend(Canned(_reply_for(frame, two)), GrabCutSegmenter()).ground(
        frame.rgb, target
    )
    assert isinstance(several, Ambiguous) and len(several.candidates) == 2
    twice = (
        _reply_for(frame, [scene.target]).replace("]\n```", "")
        + ", "
        + _reply_for(frame, [scene.target], pad=8).replace("```json\n[", "")
    )
    dup = VlmBackend(Canned(twice), GrabCutSegmenter()).ground(frame.rgb, target)
    assert isinstance(dup, Grounded)
    none = VlmBackend(Canned("```json\n[]\n```"), GrabCutSegmenter()).ground(frame.rgb, target)
    assert isinstance(none, NotFound)


def test_loaders_never_download(tmp_path: Path) -> None:
    with pytest.raises((ImportError, FileNotFoundError)):
        Qwen3VlGenerator(tmp_path / "no-such-model")
