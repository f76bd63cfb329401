"""The pretraining corpus's objects: bags of many colours and proportions, never the fine-tuning
black or plastic bag; tagged with order numbers only in the ``pretrain_tagged`` scenes.

``objects.BagSpec`` takes its colour from the ``Descriptor`` enum, which only has the paper's five
classes; ``ColouredBagSpec`` overrides the colour with its own RGB and a colour word. Its
``descriptor`` (RED or BROWN) is only a placeholder the base class requires: the pretraining
corpus grounds by object name, never through ``bag_matches``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cueflow_rt.domain import Descriptor
from cueflow_rt.sim.objects import RGB, Bag, BagSpec
from cueflow_rt.sim.scene import Scene

# Colour words the policy's tokenizer knows; red and brown (setting II's words) drawn twice as
# often so the base certainly knows them. Kept away from black, the plastic bag's white, the
# tagged bags' light blue, the arm's grey, the table's beige, the wall's olive, the crate's dark
# green (hence a light yellow-green) and the clutter's blue, purple, teal and yellow (a bag and a
# distractor box of one colour would make "the yellow bag" a question of shape, not colour).
PRETRAIN_COLOURS: dict[str, RGB] = {
    "red": (196, 28, 32),
    "brown": (122, 74, 38),
    "green": (112, 192, 50),
    "orange": (232, 122, 20),
    "pink": (236, 128, 178),
    "maroon": (112, 22, 44),
    "magenta": (200, 40, 170),
    "navy": (28, 32, 110),
}
COLOUR_WEIGHTS: dict[str, float] = {"red": 2.0, "brown": 2.0}


@dataclass(frozen=True)
class ColouredBagSpec(BagSpec):
    """A bag of its own colour, with or without an order-number tag (its descriptor is a
    placeholder, so a tag does not make it TAGGED)."""

    rgb: RGB = (0, 0, 0)
    colour_word: str = ""

    def __post_init__(self) -> None:
        pass  # BagSpec's rule ties tags to the TAGGED descriptor, which a coloured bag never is

    @property
    def colour(self) -> RGB:
        return self.rgb


def recolour_scene(
    scene: Scene, rng: np.random.Generator, jitter: int = 10, tags: bool = False
) -> list[str]:
    """Give every bag of ``scene`` its own colour (distinct words, RGB jittered), drop
    translucency, and drop tags or (``tags``) give every bag one: distinct order numbers 1-3 as
    setting III's, in any of the tag fonts. Returns the colour words in bag order. Sizes and
    poses stay (placement stays valid)."""
    words = list(PRETRAIN_COLOURS)
    weights = np.array([COLOUR_WEIGHTS.get(w, 1.0) for w in words])
    chosen = rng.choice(
        len(words), size=len(scene.world.bags), replace=False, p=weights / weights.sum()
    )
    values = rng.permutation([1, 2, 3])[: len(scene.world.bags)] if tags else None
    out = []
    for i, (bag, k) in enumerate(zip(scene.world.bags, chosen, strict=True)):
        word = words[int(k)]
        base = np.asarray(PRETRAIN_COLOURS[word])
        rgb = np.clip(base + rng.integers(-jitter, jitter + 1, 3), 0, 255)
        spec = ColouredBagSpec(
            name=f"bag_{word}",
            descriptor=Descriptor.BROWN if word == "brown" else Descriptor.RED,
            size=bag.spec.size,
            rgb=(int(rgb[0]), int(rgb[1]), int(rgb[2])),
            colour_word=word,
            tag_value=None if values is None else int(values[i]),
            tag_font=0 if values is None else int(rng.integers(0, 3)),
        )
        bag.spec = replace(spec)
        out.append(word)
    return out


def bag_word(bag: Bag) -> str:
    spec = bag.spec
    return spec.colour_word if isinstance(spec, ColouredBagSpec) else spec.descriptor.value
