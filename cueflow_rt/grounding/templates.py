"""Instruction templates: the paper's evaluation prompts (appendix, Table "List of prompts") and
our own unseen paraphrases of them, grouped by setting.

The paper's templates are evaluation prompts; the policy is trained on one fixed command per task
(``instruction.standard_command``). The paraphrases below are held out from anything the parser
was tuned on beyond its vocabulary lists: they exist to test that the parser is not a lookup
table of the paper's sentences.
"""

from __future__ import annotations

from cueflow_rt.domain import Setting

# {d}: a descriptor word (black / plastic for setting I, red / brown for setting II).
PAPER_DESCRIPTOR_TEMPLATES: tuple[str, ...] = (
    "Pick the {d} bag and put it into the box",
    "Grab {d} bag and place it in the box",
    "Take the {d} bag and drop it into the box",
    "Move the {d} bag into the box",
    "Put {d} bag into the box",
    "Place the {d} bag in the box",
)
# {v}: an order number 1-3 (setting III).
PAPER_TAG_TEMPLATES: tuple[str, ...] = (
    "Put bag with order number {v} into the box",
    "Grab bag with number {v} into the box",
    "Pick order number {v} bag and place it into the box",
)

PARAPHRASE_DESCRIPTOR_TEMPLATES: tuple[str, ...] = (
    "could you grab the {d} bag and drop it in the box please",
    "I'd like the {d} one in the box",
    "give me the {d} bag",
    "please deliver the {d} bag to the drop-off box",
    "fetch that {d} bag for me and put it in the bin",
    "the {d} bag goes into the box",
    "Bring me the {d} takeout bag.",
    "can you pick up the {d} bag, then place it inside the box?",
)
PARAPHRASE_TAG_TEMPLATES: tuple[str, ...] = (
    "Give me the bag with order number {v}",
    "please hand over order #{v}",
    "I'm here for order no. {v}, put it in the box",
    "grab the bag labelled {v} and drop it into the box",
    "deliver order {w} to the box",
    "could you pick up bag number {w} for me?",
    "the one with the number {v} on it goes in the box",
    "Put the bag tagged {v} into the box.",
)

NUMBER_WORDS = {1: "one", 2: "two", 3: "three"}

SETTING_DESCRIPTORS: dict[Setting, tuple[str, ...]] = {
    Setting.I: ("black", "plastic"),
    Setting.II: ("red", "brown"),
}


def paper_prompts(setting: Setting) -> list[str]:
    """Every prompt of the paper's table for a setting, slots filled."""
    if setting is Setting.III:
        return [t.format(v=v) for t in PAPER_TAG_TEMPLATES for v in (1, 2, 3)]
    return [t.format(d=d) for t in PAPER_DESCRIPTOR_TEMPLATES for d in SETTING_DESCRIPTORS[setting]]


def paraphrase_prompts(setting: Setting) -> list[str]:
    if setting is Setting.III:
        return [
            t.format(v=v, w=NUMBER_WORDS[v]) for t in PARAPHRASE_TAG_TEMPLATES for v in (1, 2, 3)
        ]
    return [
        t.format(d=d) for t in PARAPHRASE_DESCRIPTOR_TEMPLATES for d in SETTING_DESCRIPTORS[setting]
    ]


def prompt_for(setting: Setting, target_value: str, index: int, paraphrase: bool = False) -> str:
    """One prompt for a target (a descriptor word, or an order number as text)."""
    if setting is Setting.III:
        pool = PARAPHRASE_TAG_TEMPLATES if paraphrase else PAPER_TAG_TEMPLATES
        v = int(target_value)
        return pool[index % len(pool)].format(v=v, w=NUMBER_WORDS.get(v, str(v)))
    pool = PARAPHRASE_DESCRIPTOR_TEMPLATES if paraphrase else PAPER_DESCRIPTOR_TEMPLATES
    return pool[index % len(pool)].format(d=target_value)
