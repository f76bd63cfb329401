"""System 2, language half: parse a free-form request into a target specification and rewrite it
into the standardized command of the training demonstrations (paper, appendix "Ours").

The task is always the same (pick one bag, put it in the drop-off box); what varies is how the
user names the bag. The parser therefore looks for the target specification only (a descriptor
word, an order number) and keeps it apart from the command, which is rebuilt from a fixed
template. Anything it cannot resolve to exactly one target is a ``ParseFailure`` with a reason the
runtime can show the user, never a guess.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from cueflow_rt.domain import Setting

# The fixed training command. The fine-tuning demonstrations and the rewriting both use it, so
# they cannot drift apart.
COMMAND_TEMPLATE = "pick up the {target} and put it into the box"
GENERIC_COMMAND = COMMAND_TEMPLATE.format(target="bag")

# Canonical descriptor -> words that mean it. Colour words outside the paper's four are kept so
# "the green bag" parses (and then grounds to nothing or to a distractor), instead of failing to
# parse for a reason the user would not understand.
DESCRIPTOR_WORDS: dict[str, tuple[str, ...]] = {
    "black": ("black",),
    "plastic": ("plastic", "transparent", "clear", "see-through", "translucent"),
    "red": ("red", "crimson", "scarlet"),
    "brown": ("brown", "kraft"),
    "white": ("white",),
    "green": ("green", "lime"),
    "teal": ("teal", "turquoise", "cyan"),
    # Compound names first, so "navy blue" is navy and not also blue.
    "navy": ("navy blue", "navy"),
    "blue": ("blue",),
    "yellow": ("yellow",),
    "orange": ("orange",),
    "purple": ("purple", "violet", "lilac"),
    "magenta": ("magenta", "fuchsia"),
    "maroon": ("maroon", "burgundy"),
    "grey": ("grey", "gray", "silver"),
    "pink": ("pink",),
}
SEEN_DESCRIPTORS = frozenset({"black", "plastic"})
KNOWN_WORD_DESCRIPTORS = frozenset({"red", "brown"})

_NUMBER_WORDS = {
    "zero": 0,
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
}
_TAG_PATTERNS = (
    re.compile(r"\borders?\s*(?:number|no\.?|num\.?|#)?\s*#?\s*(\d+)\b"),
    re.compile(r"(?:\bnumber|\bno\.|\bnum\.?|#)\s*(\d+)\b"),
    re.compile(r"\b(?:labell?ed|tagged|marked|numbered)\s+(?:with\s+)?(?:an?\s+|the\s+)?#?(\d+)\b"),
)
_NEGATION = re.compile(r"\b(?:not|except|other than|instead of)\b|n't\b")
_OTHER_DESTINATION = re.compile(
    r"\b(?:on|onto|under|beside|next to)\s+the\s+(?:table|shelf|floor)\b"
)


@dataclass(frozen=True)
class TargetSpec:
    """Which bag: a descriptor word (canonical, see ``DESCRIPTOR_WORDS``), an order number, or
    both (the tag decides, the descriptor is kept for the record)."""

    descriptor: str | None = None
    tag_value: int | None = None

    def __post_init__(self) -> None:
        if self.descriptor is None and self.tag_value is None:
            raise ValueError("a target needs a descriptor or a tag value")

    def phrase(self) -> str:
        if self.tag_value is not None:
            lead = f"{self.descriptor} " if self.descriptor else ""
            return f"{lead}bag with order number {self.tag_value}"
        return f"{self.descriptor} bag"

    @property
    def setting(self) -> Setting | None:
        """The paper's setting this target belongs to, if any."""
        if self.tag_value is not None:
            return Setting.III
        if self.descriptor in SEEN_DESCRIPTORS:
            return Setting.I
        if self.descriptor in KNOWN_WORD_DESCRIPTORS:
            return Setting.II
        return None


@dataclass(frozen=True)
class ParsedInstruction:
    raw: str
    target: TargetSpec

    @property
    def command(self) -> str:
        """The standardized command, target kept: what a policy trained on named targets gets."""
        return COMMAND_TEMPLATE.format(target=self.target.phrase())

    @property
    def generic_command(self) -> str:
        """The standardized command with the target removed: the cue carries the target."""
        return GENERIC_COMMAND


class ParseFailureKind(enum.Enum):
    NO_TARGET = "no_target"  # nothing names a bag: ask again
    SEVERAL_TARGETS = "several_targets"  # two different bags named: ask which
    UNSUPPORTED = "unsupported"  # negation, another destination: refuse


@dataclass(frozen=True)
class ParseFailure:
    raw: str
    kind: ParseFailureKind
    reason: str


def _normalize(text: str) -> str:
    text = text.lower().replace("\u2019", "'")  # typographic apostrophe
    words = re.split(r"(\W+)", text)
    return "".join(str(_NUMBER_WORDS[w]) if w in _NUMBER_WORDS else w for w in words)


def _descriptors(text: str) -> list[str]:
    found: list[str] = []
    # Longest names first, each match blanked out: "navy blue" names one colour.
    names = sorted(
        ((w, c) for c, words in DESCRIPTOR_WORDS.items() for w in words), key=lambda wc: -len(wc[0])
    )
    for word, canonical in names:
        pattern = rf"(?<![\w-]){re.escape(word)}(?![\w-])"
        if re.search(pattern, text):
            if canonical not in found:
                found.append(canonical)
            text = re.sub(pattern, " ", text)
    order = list(DESCRIPTOR_WORDS)
    return sorted(found, key=order.index)


def _tag_values(text: str) -> set[int]:
    values: set[int] = set()
    for pattern in _TAG_PATTERNS:
        values.update(int(m) for m in pattern.findall(text))
    return values


def parse_instruction(raw: str) -> ParsedInstruction | ParseFailure:
    text = _normalize(raw)
    if _NEGATION.search(text):
        return ParseFailure(
            raw, ParseFailureKind.UNSUPPORTED, "negated references are not supported"
        )
    if _OTHER_DESTINATION.search(text):
        return ParseFailure(
            raw, ParseFailureKind.UNSUPPORTED, "the only destination is the drop-off box"
        )
    descriptors = _descriptors(text)
    tags = _tag_values(text)
    if len(tags) > 1:
        listed = ", ".join(str(v) for v in sorted(tags))
        return ParseFailure(
            raw, ParseFailureKind.SEVERAL_TARGETS, f"several order numbers: {listed}"
        )
    if len(descriptors) > 1:
        return ParseFailure(
            raw,
            ParseFailureKind.SEVERAL_TARGETS,
            f"several descriptors: {', '.join(descriptors)}",
        )
    descriptor = descriptors[0] if descriptors else None
    tag = next(iter(tags)) if tags else None
    if descriptor is None and tag is None:
        return ParseFailure(
            raw, ParseFailureKind.NO_TARGET, "no colour, material or order number names the bag"
        )
    return ParsedInstruction(raw, TargetSpec(descriptor, tag))
