"""System 2 in one call: raw instruction + first frame -> the policy's prompt and cue, or a typed
reason there is none (the runtime asks again or refuses; it never gets an invented cue)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from cueflow_rt.grounding.cue import Cue, CueConfig, make_cue
from cueflow_rt.grounding.instruction import ParsedInstruction, ParseFailure, parse_instruction
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import (
    Ambiguous,
    Grounded,
    GroundingBackend,
    NotFound,
    RgbImage,
)


class NoCueKind(enum.Enum):
    UNPARSED = "unparsed"  # the instruction names no single bag: ask again
    NOT_FOUND = "not_found"  # nothing in view matches: ask again, or look elsewhere
    HIDDEN = "hidden"  # not found, but a candidate is partly hidden: clear the view, look again
    AMBIGUOUS = "ambiguous"  # several match: ask which


@dataclass(frozen=True, eq=False)
class CueReady:
    parsed: ParsedInstruction
    grounded: Grounded
    cue: Cue
    prompt: str  # what the policy is given (the standardized command, or the generic one)


@dataclass(frozen=True, eq=False)
class NoCue:
    kind: NoCueKind
    reason: str
    parsed: ParsedInstruction | None = None
    result: NotFound | Ambiguous | ParseFailure | None = field(default=None)


def ground_instruction(
    image: RgbImage,
    instruction: str,
    backend: GroundingBackend,
    transform: PolicyImageTransform,
    cue_config: CueConfig | None = None,
    generic_prompt: bool = True,
) -> CueReady | NoCue:
    """Parse, ground in the full-resolution frame, build the cue on the policy's grid.

    ``generic_prompt`` gives the policy the command without the target (the cue carries it);
    otherwise the standardized command with the target phrase.
    """
    parsed = parse_instruction(instruction)
    if isinstance(parsed, ParseFailure):
        return NoCue(NoCueKind.UNPARSED, parsed.reason, None, parsed)
    result = backend.ground(image, parsed.target)
    if isinstance(result, NotFound):
        kind = NoCueKind.HIDDEN if result.hidden_candidates else NoCueKind.NOT_FOUND
        return NoCue(kind, result.reason, parsed, result)
    if isinstance(result, Ambiguous):
        return NoCue(NoCueKind.AMBIGUOUS, result.reason, parsed, result)
    cue = make_cue(transform, result.target.mask, cue_config)
    prompt = parsed.generic_command if generic_prompt else parsed.command
    return CueReady(parsed, result, cue, prompt)
