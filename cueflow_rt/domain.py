"""The delivery task's vocabulary, shared by the simulator and System 2: the paper's three
settings (§4.1), what a user may call a bag, and which bags each setting asks for.

Plain enums and one table, no behaviour: the simulator builds scenes from them and the
instruction parser names settings with them, without either importing the other.
"""

from __future__ import annotations

import enum


class Setting(enum.Enum):
    I = "I"  # noqa: E741 - the paper's name
    II = "II"
    III = "III"


class Descriptor(enum.Enum):
    """What a user may call a bag. BLACK and PLASTIC are the fine-tuning bags (setting I), RED and
    BROWN unseen bags with words the base policy knows (setting II), TAGGED the order-number bags
    (setting III: unseen objects, novel language)."""

    BLACK = "black"
    PLASTIC = "plastic"
    RED = "red"
    BROWN = "brown"
    TAGGED = "tagged"


TARGET_DESCRIPTORS: dict[Setting, tuple[Descriptor, ...]] = {
    Setting.I: (Descriptor.BLACK, Descriptor.PLASTIC),
    Setting.II: (Descriptor.RED, Descriptor.BROWN),
    Setting.III: (Descriptor.TAGGED,),
}

__all__ = ["TARGET_DESCRIPTORS", "Descriptor", "Setting"]
