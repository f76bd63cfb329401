"""System 2: instruction parsing and rewriting, grounding backends, and the spatial cue.

``parse_instruction`` turns a request into a ``TargetSpec`` plus the standardized command; a
``GroundingBackend`` (``OfflineBackend`` from pixels; ``sim.oracle.OracleBackend`` from the
simulator's state, for training and labelled oracle rows; ``grounding.vlm.VlmBackend``, a VLM
plus a segmenter from local weights) returns ``Grounded``, ``NotFound`` or ``Ambiguous``; ``make_cue`` maps the mask
through the policy's ``PolicyImageTransform`` onto its patch grid.

``ground_instruction`` does all of it in one call and returns ``CueReady`` or ``NoCue``.

No torch at import time: the offline path is numpy and OpenCV only; the VLM loaders import
transformers when they are built.
"""

from cueflow_rt.grounding.cue import (
    DEFAULT_NEGATIVES,
    SHIFT_MAGNITUDES,
    CueConfig,
    bbox_cue,
    binary_cue,
    gaussian_cue,
    make_cue,
    shift_cue,
    spatial_shift_negatives,
    zero_cue,
)
from cueflow_rt.grounding.instruction import (
    COMMAND_TEMPLATE,
    GENERIC_COMMAND,
    ParsedInstruction,
    ParseFailure,
    ParseFailureKind,
    TargetSpec,
    parse_instruction,
)
from cueflow_rt.grounding.offline import OfflineBackend, OfflineConfig
from cueflow_rt.grounding.system2 import CueReady, NoCue, NoCueKind, ground_instruction
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import (
    Ambiguous,
    Grounded,
    GroundingBackend,
    GroundingResult,
    NotFound,
    TargetMask,
)

__all__ = [
    "COMMAND_TEMPLATE",
    "DEFAULT_NEGATIVES",
    "GENERIC_COMMAND",
    "SHIFT_MAGNITUDES",
    "Ambiguous",
    "CueConfig",
    "CueReady",
    "Grounded",
    "GroundingBackend",
    "GroundingResult",
    "NoCue",
    "NoCueKind",
    "NotFound",
    "OfflineBackend",
    "OfflineConfig",
    "ParseFailure",
    "ParseFailureKind",
    "ParsedInstruction",
    "PolicyImageTransform",
    "TargetMask",
    "TargetSpec",
    "bbox_cue",
    "binary_cue",
    "gaussian_cue",
    "ground_instruction",
    "make_cue",
    "parse_instruction",
    "shift_cue",
    "spatial_shift_negatives",
    "zero_cue",
]
