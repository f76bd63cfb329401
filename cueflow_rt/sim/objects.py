"""The world state: plain dataclasses, no behaviour beyond geometry.

Later work (grasp and success rules, the scripted expert, real-time and fast stepping) reads and
mutates a ``WorldState``; the renderer only reads it. Object specs are frozen; poses live on the
mutable state objects so a step (or a test moving the target mid-episode) changes one field.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cueflow_rt.domain import Descriptor
from cueflow_rt.sim.geometry import Array, Cuboid, Pose

RGB = tuple[int, int, int]


# Base colours (RGB). Chosen so that no two descriptor classes, the arm, the table, the crate and
# the clutter share an HSV region: the offline grounding has to tell them apart from pixels alone.
BAG_COLOURS: dict[Descriptor, RGB] = {
    Descriptor.BLACK: (24, 24, 27),
    Descriptor.PLASTIC: (236, 238, 240),
    Descriptor.RED: (196, 28, 32),
    Descriptor.BROWN: (122, 74, 38),
    Descriptor.TAGGED: (132, 170, 214),  # light blue paper, never a descriptor word
}
TABLE_COLOUR: RGB = (140, 128, 110)  # beige-grey: low saturation, bright
WALL_COLOUR: RGB = (150, 160, 120)  # olive: far from the arm's grey and every class
ARM_COLOUR: RGB = (110, 112, 118)  # darker than any plastic face, brighter than black
CRATE_COLOUR: RGB = (40, 118, 64)
TAG_COLOUR: RGB = (250, 250, 250)
INK_COLOUR: RGB = (10, 10, 10)
CLUTTER_COLOURS: tuple[RGB, ...] = ((52, 84, 190), (120, 60, 160), (60, 170, 170), (214, 196, 40))


@dataclass(frozen=True)
class BagSpec:
    """A takeout bag: a box body with a thin handle bar on top (the grasp region)."""

    name: str
    descriptor: Descriptor
    size: tuple[float, float, float] = (0.08, 0.11, 0.12)  # depth (x), width (y), height (z)
    tag_value: int | None = None
    tag_font: int = 0  # index into the renderer's tag fonts
    translucency: float = 0.0  # 0 opaque; plastic bags let some of the scene through

    def __post_init__(self) -> None:
        if (self.descriptor is Descriptor.TAGGED) != (self.tag_value is not None):
            raise ValueError(f"bag {self.name!r}: a tag value goes with, and only with, TAGGED")

    @property
    def colour(self) -> RGB:
        return BAG_COLOURS[self.descriptor]

    @property
    def body(self) -> Cuboid:
        d, w, h = self.size
        return Cuboid((d, w, h), (0.0, 0.0, h / 2))

    @property
    def handle(self) -> Cuboid:
        _, w, h = self.size
        return Cuboid((0.012, 0.6 * w, 0.03), (0.0, 0.0, h + 0.015))

    @property
    def grasp_point_local(self) -> Array:
        """Where the gripper closes: the middle of the handle, in the bag frame."""
        return np.array([0.0, 0.0, self.size[2] + 0.015])


@dataclass
class Bag:
    """A bag in the world. ``pose`` is the bag frame (origin at the bottom centre, the tag on the
    bag's -x face) in the world; while attached it is recomputed from the gripper."""

    spec: BagSpec
    pose: Pose

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def grasp_point(self) -> Array:
        """Where the gripper closes on this bag, in the world frame."""
        point: Array = self.pose.apply(self.spec.grasp_point_local[None])[0]
        return point


@dataclass(frozen=True)
class Clutter:
    """A distractor that is not a bag (a carton, a cup), never the target."""

    name: str
    shape: Cuboid
    colour: RGB


@dataclass
class ClutterItem:
    spec: Clutter
    pose: Pose

    @property
    def name(self) -> str:
        return self.spec.name


@dataclass(frozen=True)
class DropBox:
    """The open drop-off crate at a fixed place: inner size (depth, width, height)."""

    pose: Pose
    size: tuple[float, float, float] = (0.20, 0.26, 0.09)
    wall: float = 0.01

    def panels(self) -> tuple[Cuboid, ...]:
        """Floor first, then the four walls, in the crate frame (origin at the bottom centre)."""
        d, w, h = self.size
        t = self.wall
        return (
            Cuboid((d + 2 * t, w + 2 * t, t), (0.0, 0.0, t / 2)),
            Cuboid((t, w + 2 * t, h), (-(d + t) / 2, 0.0, h / 2)),
            Cuboid((t, w + 2 * t, h), ((d + t) / 2, 0.0, h / 2)),
            Cuboid((d, t, h), (0.0, -(w + t) / 2, h / 2)),
            Cuboid((d, t, h), (0.0, (w + t) / 2, h / 2)),
        )

    def contains(self, point_world: Array) -> bool:
        """True when a world point lies inside the crate's inner volume (extended upwards a bag
        height, so a bag resting on the floor counts)."""
        local = self.pose.inverse().apply(np.asarray(point_world)[None])[0]
        d, w, _ = self.size
        return bool(abs(local[0]) <= d / 2 and abs(local[1]) <= w / 2 and local[2] >= -0.01)


@dataclass
class ArmState:
    """Joint angles (rad) and the gripper opening (m, jaw to jaw)."""

    q: Array
    gripper_opening: float = 0.07


@dataclass
class WorldState:
    bags: list[Bag]
    clutter: list[ClutterItem]
    drop_box: DropBox
    arm: ArmState
    attached_bag: str | None = None  # the name of the bag held by the gripper
    # The bag frame in the gripper (TCP) frame, fixed at the moment of attachment.
    attach_offset: Pose | None = None
    time_s: float = 0.0
    delivered: list[str] = field(default_factory=list)

    def bag(self, name: str) -> Bag:
        for bag in self.bags:
            if bag.name == name:
                return bag
        raise KeyError(name)

    def move_object(self, name: str, pose: Pose) -> None:
        """Put a bag or distractor somewhere else mid-episode (the paper's reactivity test moves
        the target after its cue was grounded). A bag in the gripper cannot be moved."""
        if name == self.attached_bag:
            raise ValueError(f"{name} is in the gripper")
        for bag in self.bags:
            if bag.name == name:
                bag.pose = pose
                return
        for item in self.clutter:
            if item.name == name:
                item.pose = pose
                return
        raise KeyError(name)

    def object_names(self) -> list[str]:
        """Names of every object that the renderer gives an id, in id order (id = index + 1)."""
        return [b.name for b in self.bags] + [c.name for c in self.clutter]
