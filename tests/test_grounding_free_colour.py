"""Plain colour words that are not a bag descriptor ("the green bag", "the yellow one"): parsed,
then grounded by segmenting that colour, on the pretraining corpus's many-coloured scenes."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.instruction import ParsedInstruction, TargetSpec, parse_instruction
from cueflow_rt.grounding.offline import FREE_COLOUR_CLASSES, OfflineBackend
from cueflow_rt.grounding.types import Ambiguous, Grounded, NotFound
from cueflow_rt.sim.corpora import episode_spec
from cueflow_rt.sim.geometry import Cuboid, Pose
from cueflow_rt.sim.objects import CLUTTER_COLOURS, Clutter, ClutterItem
from cueflow_rt.sim.pretrain_objects import PRETRAIN_COLOURS, bag_word
from cueflow_rt.sim.render import CRATE_ID, Frame, Renderer, RenderOptions
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(PiperKinematics.from_profile("piper"), RenderOptions(noise_std=2.0))


def _render(renderer: Renderer, scene: Scene) -> Frame:
    return renderer.render(
        scene.world, scene.third_person.camera(0), with_ids=True, rng=np.random.default_rng(1)
    )


def _object_under(frame: Frame, mask: np.ndarray) -> str:
    assert frame.ids is not None
    oid = int(np.argmax(np.bincount(frame.ids[mask], minlength=256)))
    return frame.names[oid - 1] if 0 < oid <= len(frame.names) else f"id {oid}"


@pytest.mark.parametrize(
    ("text", "descriptor"),
    [
        ("the green bag", "green"),
        ("the yellow one", "yellow"),
        ("Bring me the navy blue bag", "navy"),
        ("grab the turquoise bag", "teal"),
        ("put the fuchsia bag in the box", "magenta"),
        ("the burgundy bag please", "maroon"),
        ("pick the pink bag", "pink"),
        ("the orange bag", "orange"),
    ],
)
def test_plain_colour_words_parse(text: str, descriptor: str) -> None:
    parsed = parse_instruction(text)
    assert isinstance(parsed, ParsedInstruction), parsed
    assert parsed.target == TargetSpec(descriptor=descriptor)
    assert parsed.target.setting is None  # none of the paper's settings


def test_every_pretraining_colour_other_than_the_descriptors_has_a_model() -> None:
    for word in PRETRAIN_COLOURS:
        parsed = parse_instruction(f"the {word} bag")
        assert isinstance(parsed, ParsedInstruction), word
        d = parsed.target.descriptor
        assert d in FREE_COLOUR_CLASSES or d in ("red", "brown"), word


def test_grounds_pretraining_colours(cameras: CameraSetup, renderer: Renderer) -> None:
    """Every bag of several pretraining scenes, asked for by its colour word, is the object under
    the returned mask; the crate (dark green) is never what "green" grounds to."""
    backend = OfflineBackend()
    asked: set[str] = set()
    for seed in range(6):
        scene = episode_spec("pretrain", seed, cameras).scene
        frame = _render(renderer, scene)
        for bag in scene.world.bags:
            word = bag_word(bag)
            if word not in FREE_COLOUR_CLASSES:
                continue  # red and brown are the descriptor classes, tested elsewhere
            if frame.object_mask(bag.name).sum() < 400:
                continue  # (almost) hidden behind another bag: cannot be asked for
            asked.add(word)
            result = backend.ground(frame.rgb, TargetSpec(descriptor=word))
            assert isinstance(result, Grounded), (seed, word, result)
            assert _object_under(frame, result.target.mask) == bag.name, (seed, word)
            truth = frame.object_mask(bag.name)
            iou = (truth & result.target.mask).sum() / (truth | result.target.mask).sum()
            assert iou > 0.7, (seed, word, iou)
    assert len(asked) >= 4, asked  # the seeds cover most of the corpus's colours


def test_absent_colour_is_not_found_and_the_crate_is_not_green(
    cameras: CameraSetup, renderer: Renderer
) -> None:
    scene = build_scene(Setting.I, 4, Viewpoint.TRAINING, cameras)
    scene.world.clutter.clear()
    frame = _render(renderer, scene)
    assert frame.ids is not None and (frame.ids == CRATE_ID).sum() > 2000  # the crate is in view
    backend = OfflineBackend()
    for word in ("green", "teal", "orange", "pink", "magenta", "maroon", "navy", "yellow"):
        result = backend.ground(frame.rgb, TargetSpec(descriptor=word))
        assert isinstance(result, NotFound), (word, result)
    # "white" segments like the plastic bag's class: the white bag is there.
    white = backend.ground(frame.rgb, TargetSpec(descriptor="white"))
    assert isinstance(white, Grounded)
    assert _object_under(frame, white.target.mask) == "bag_plastic"


def test_two_objects_of_one_colour_are_ambiguous(cameras: CameraSetup, renderer: Renderer) -> None:
    scene = build_scene(Setting.I, 4, Viewpoint.TRAINING, cameras)
    scene.world.clutter.clear()
    yellow = next(c for c in CLUTTER_COLOURS if c[0] > 200 and c[2] < 100)
    for i, y in enumerate((-0.3, 0.25)):
        spec = Clutter(f"yellow_{i}", Cuboid((0.07, 0.07, 0.09), (0.0, 0.0, 0.045)), yellow)
        scene.world.clutter.append(ClutterItem(spec, Pose.from_xyz_yaw(0.55, y, 0.0, 0.2)))
    result = OfflineBackend().ground(_render(renderer, scene).rgb, TargetSpec(descriptor="yellow"))
    assert isinstance(result, Ambiguous), result
    assert len(result.candidates) == 2
