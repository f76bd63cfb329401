"""System 2 end to end: instruction + frame -> prompt and cue, or a typed reason."""

from __future__ import annotations

import cv2
import numpy as np

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding import OfflineBackend, PolicyImageTransform
from cueflow_rt.grounding.system2 import CueReady, NoCue, NoCueKind, ground_instruction
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


def test_instruction_to_cue_and_typed_refusals() -> None:
    scene = build_scene(Setting.III, 4, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0), with_ids=True
    )
    transform = PolicyImageTransform(1280, 720)
    value = scene.target_bag.spec.tag_value
    backend = OfflineBackend()

    ready = ground_instruction(
        frame.rgb, f"Give me the bag with order number {value}", backend, transform
    )
    assert isinstance(ready, CueReady)
    assert ready.prompt == "pick up the bag and put it into the box"
    assert ready.cue.shape == transform.grid_shape and ready.cue.max() == 1.0
    r, c = np.unravel_index(int(np.argmax(ready.cue)), ready.cue.shape)
    assert ready.grounded.target.mask[frame.object_mask(scene.target)].mean() > 0.8
    assert (int(r), int(c)) == transform.patch_index(ready.grounded.target.centroid)

    named = ground_instruction(
        frame.rgb, f"order {value} please", backend, transform, generic_prompt=False
    )
    assert isinstance(named, CueReady)
    assert named.prompt == f"pick up the bag with order number {value} and put it into the box"

    missing = ground_instruction(frame.rgb, "the bag with order number 8", backend, transform)
    assert isinstance(missing, NoCue) and missing.kind is NoCueKind.NOT_FOUND
    vague = ground_instruction(frame.rgb, "put it in the box", backend, transform)
    assert isinstance(vague, NoCue) and vague.kind is NoCueKind.UNPARSED


def test_a_cut_tag_asks_to_look_again() -> None:
    # A white sticker printed "2" on a light-blue bag, half covered by something grey.
    image = np.full((120, 120, 3), (132, 170, 214), dtype=np.uint8)
    cv2.rectangle(image, (40, 40), (80, 80), (250, 250, 250), -1)
    cv2.putText(image, "2", (50, 72), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (10, 10, 10), 3, cv2.LINE_AA)
    cv2.rectangle(image, (60, 30), (100, 100), (110, 112, 118), -1)
    transform = PolicyImageTransform(120, 120)
    hidden = ground_instruction(image, "order number 2", OfflineBackend(), transform)
    assert isinstance(hidden, NoCue) and hidden.kind is NoCueKind.HIDDEN, hidden
    clear = np.full((120, 120, 3), (132, 170, 214), dtype=np.uint8)
    absent = ground_instruction(clear, "order number 2", OfflineBackend(), transform)
    assert isinstance(absent, NoCue) and absent.kind is NoCueKind.NOT_FOUND
