"""The ground-truth grounding backend (an ORACLE): reads the simulator's state and id buffer, not
pixels. It lives with the simulator it reads; System 2 knows it only as a ``GroundingBackend``.

For training cues, dataset target masks and oracle rows in evaluations, which must say so. The
masks are what the camera sees of the object (occlusion included), the same quantity the
pixel-based backends estimate.
"""

from __future__ import annotations

from cueflow_rt.domain import Descriptor
from cueflow_rt.grounding.instruction import TargetSpec
from cueflow_rt.grounding.types import (
    Ambiguous,
    Grounded,
    GroundingResult,
    NotFound,
    RgbImage,
    TargetMask,
)
from cueflow_rt.sim.objects import Bag, WorldState
from cueflow_rt.sim.render import Frame


def bag_matches(bag: Bag, target: TargetSpec) -> bool:
    if target.tag_value is not None:
        return bag.spec.tag_value == target.tag_value
    return bag.spec.descriptor is not Descriptor.TAGGED and bag.spec.descriptor.value == (
        target.descriptor
    )


class OracleBackend:
    """Ground truth for one rendered frame (rendered ``with_ids=True``)."""

    name = "oracle"
    is_oracle = True

    def __init__(self, world: WorldState, frame: Frame) -> None:
        if frame.ids is None:
            raise ValueError("the oracle needs a frame rendered with an id buffer")
        self.world = world
        self.frame = frame

    def ground(self, image: RgbImage, target: TargetSpec) -> GroundingResult:
        if image.shape[:2] != self.frame.rgb.shape[:2]:
            raise ValueError("the oracle grounds the frame it was built for")
        matches = [b for b in self.world.bags if bag_matches(b, target)]
        if not matches:
            return NotFound(f"no {target.phrase()} in the scene", self.name)
        masks = []
        for bag in matches:
            mask = self.frame.object_mask(bag.name)
            if mask.any():
                masks.append(TargetMask.from_mask(mask, 1.0, bag.name))
        if not masks:
            return NotFound(f"the {target.phrase()} is out of view or hidden", self.name)
        if len(masks) > 1:
            return Ambiguous(tuple(masks), f"{len(masks)} bags match", self.name)
        return Grounded(masks[0], (), self.name)


def visible_fraction(frame: Frame, unoccluded: Frame, name: str) -> float:
    """How much of an object the camera sees, against a render without occluders."""
    full = int(unoccluded.object_mask(name).sum())
    return float(frame.object_mask(name).sum()) / full if full else 0.0


__all__ = ["OracleBackend", "bag_matches", "visible_fraction"]
