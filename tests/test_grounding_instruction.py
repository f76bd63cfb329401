"""Instruction parsing and rewriting (System 2, language half)."""

from __future__ import annotations

import pytest

from cueflow_rt.grounding.instruction import (
    GENERIC_COMMAND,
    ParsedInstruction,
    ParseFailure,
    ParseFailureKind,
    TargetSpec,
    parse_instruction,
)
from cueflow_rt.grounding.templates import (
    PAPER_DESCRIPTOR_TEMPLATES,
    PAPER_TAG_TEMPLATES,
    paper_prompts,
    paraphrase_prompts,
)
from cueflow_rt.sim.scene import Setting


def _parsed(text: str) -> ParsedInstruction:
    result = parse_instruction(text)
    assert isinstance(result, ParsedInstruction), (text, result)
    return result


@pytest.mark.parametrize("setting", list(Setting))
@pytest.mark.parametrize("source", [paper_prompts, paraphrase_prompts])
def test_every_template_parses_to_its_target(setting: Setting, source: object) -> None:
    prompts = source(setting)  # type: ignore[operator]
    assert prompts
    for prompt in prompts:
        target = _parsed(prompt).target
        assert target.setting is setting, prompt
        if setting is Setting.III:
            assert target.tag_value is not None and str(target.tag_value) in prompt.replace(
                "one", "1"
            ).replace("two", "2").replace("three", "3")
        else:
            assert target.descriptor is not None and target.descriptor in prompt


def test_the_paper_table_is_covered() -> None:
    assert len(PAPER_DESCRIPTOR_TEMPLATES) == 6
    assert len(PAPER_TAG_TEMPLATES) == 3
    assert len(paper_prompts(Setting.I)) == 12  # 6 templates x black, plastic
    assert len(paper_prompts(Setting.III)) == 9  # 3 templates x 1, 2, 3


def test_rewriting_keeps_only_the_target() -> None:
    a = _parsed("Could you grab the RED bag and drop it in the box, please?")
    b = _parsed("Place the red bag in the box")
    assert a.target == b.target == TargetSpec(descriptor="red")
    assert a.command == b.command == "pick up the red bag and put it into the box"
    assert a.generic_command == GENERIC_COMMAND == "pick up the bag and put it into the box"
    tag = _parsed("Give me the bag with order number 2")
    assert tag.target == TargetSpec(tag_value=2)
    assert tag.command == "pick up the bag with order number 2 and put it into the box"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("grab the bag with order no. 3", TargetSpec(tag_value=3)),
        ("hand me order #1", TargetSpec(tag_value=1)),
        ("the one labelled 2, please", TargetSpec(tag_value=2)),
        ("deliver order two", TargetSpec(tag_value=2)),
        ("the transparent bag goes in the bin", TargetSpec(descriptor="plastic")),
        ("I'd like the black one", TargetSpec(descriptor="black")),
        ("the red bag with number 3", TargetSpec(descriptor="red", tag_value=3)),
        ("pick up the green bag", TargetSpec(descriptor="green")),
    ],
)
def test_unseen_phrasings(text: str, expected: TargetSpec) -> None:
    assert _parsed(text).target == expected


@pytest.mark.parametrize(
    ("text", "kind"),
    [
        ("put it in the box", ParseFailureKind.NO_TARGET),
        ("pick the bag and place it into the box", ParseFailureKind.NO_TARGET),
        ("the red or the brown bag", ParseFailureKind.SEVERAL_TARGETS),
        ("orders 1 and order 2", ParseFailureKind.SEVERAL_TARGETS),
        ("put order number 1 and order number 3 into the box", ParseFailureKind.SEVERAL_TARGETS),
        ("not the red bag", ParseFailureKind.UNSUPPORTED),
        ("don't touch the black bag", ParseFailureKind.UNSUPPORTED),
        ("put the red bag on the table", ParseFailureKind.UNSUPPORTED),
    ],
)
def test_failures_are_typed(text: str, kind: ParseFailureKind) -> None:
    result = parse_instruction(text)
    assert isinstance(result, ParseFailure)
    assert result.kind is kind
    assert result.reason


def test_target_spec_needs_something() -> None:
    with pytest.raises(ValueError):
        TargetSpec()
