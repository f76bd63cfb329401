"""Language grounding: the flow loss plus an auxiliary loss that makes the prefix find the bag
the instruction names (``cueflow train base --language-grounding W``).

Why: the bases trained with the flow loss alone do not read the colour word. In the word-swap
test (``eval/word_swap.py``) on held-out scenes, naming the other bag at the first frame moves
the chunk's end by 1.3 cm, where the expert's plan moves 17.4 cm. The flow loss asks for the word
only in the few frames before the arm's heading gives the target away, a gradient too small to
build the word-to-pixels path. The grounding head (``policy/grounding_head.py``) asks for it on
every frame: from the prefix's third-person tokens, predict the named bag's heatmap (the
corpus's cue of the instructed bag). The images carry no mark, so only the words can say which
bag. Measured (``docs/results/relabel.md``): with relabelled states (``sim/relabel.py``) and
this loss the chunk follows the word; with relabelled states alone it does not.

The auxiliary term counts a sample only where its prompt names the bag the cue marks and the
gripper is still open:

- a sample whose instruction language dropout replaced with the generic prompt names no bag,
  nor does one whose own instruction is the generic prompt;
- once the gripper closes the bag moves with it, and the cue (made on the first frame) no
  longer marks where it is.

The head is trained beside the base and saved next to it (``grounding_head.safetensors``), so
that a run resumes with it; the served base never loads it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from cueflow_rt.grounding.instruction import GENERIC_COMMAND
from cueflow_rt.policy.checkpoint import save_base
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.policy.flow_loss import base_flow_loss, choose_instructions
from cueflow_rt.policy.grounding_head import (
    GroundingHead,
    PrefixTap,
    grounding_loss,
    head_for_run,
    save_head,
)
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.tokenizer import WordTokenizer

if TYPE_CHECKING:
    from cueflow_rt.policy.train import BaseTrainConfig, ObjectiveParts

# The gripper counts as open above this opening (m): the expert's open width is 0.07.
OPEN_GRIPPER_M = 0.065


def check_grounding_weight(weight: float) -> None:
    if not weight >= 0:
        raise AugmentConfigError(f"--language-grounding is a weight >= 0, got {weight}")


def grounded_samples(
    batch: Batch, prompts: list[str], generic: tuple[str | None, ...] = (GENERIC_COMMAND,)
) -> torch.Tensor:
    """(B,) True where the prompt is the sample's own instruction, that instruction is not a
    generic prompt (it names a bag), and the gripper is open (the cue marks where the named bag
    still is)."""
    named = [
        p == own and own not in generic for p, own in zip(prompts, batch.instructions, strict=True)
    ]
    named_t = torch.tensor(named, dtype=torch.bool, device=batch.state.device)
    return named_t & (batch.state[:, -1] >= OPEN_GRIPPER_M)


def language_grounding_loss(
    model: CueflowVLA,
    head: GroundingHead,
    tap: PrefixTap,
    tokenizer: WordTokenizer,
    batch: Batch,
    generator: torch.Generator,
    config: BaseTrainConfig,
    weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The base's flow loss on the batch plus ``weight`` times the grounding loss of the same
    prefix, on the samples :func:`grounded_samples` keeps."""
    prompts = choose_instructions(
        batch, config.generic_prompt_prob, generator, config.generic_prompt
    )
    keep = grounded_samples(batch, prompts, (GENERIC_COMMAND, config.generic_prompt))
    tap.memory = None
    flow, metrics = base_flow_loss(
        model, tokenizer, replace(batch, instructions=tuple(prompts)), generator,
        prompt_noise=config.prompt_noise, low_tau_share=config.low_tau_share,
    )  # fmt: skip
    if tap.memory is None:
        raise RuntimeError("the prefix tap saw no forward pass")
    logits = head(tap.memory)
    aux = grounding_loss(logits[keep], batch.cue[keep]) if bool(keep.any()) else logits.sum() * 0
    loss = flow + weight * aux
    return loss, {**metrics, "grounding": float(aux.detach()), "loss": float(loss.detach())}


@dataclass(frozen=True)
class LanguageGroundingObjective:
    """The flow objective (augmentation and prompt noise included) plus the grounding head."""

    weight: float = 0.1

    def parts(
        self,
        model: CueflowVLA,
        tokenizer: WordTokenizer,
        config: BaseTrainConfig,
        out: Path,
        resuming: bool,
    ) -> ObjectiveParts:
        from cueflow_rt.policy.train import ObjectiveParts, training_batch

        head, tap = head_for_run(model, out, resuming)

        def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
            batch = training_batch(batch, config, g, model.config.image_tokens_per_camera)
            return language_grounding_loss(model, head, tap, tokenizer, batch, g, config,
                                           self.weight)  # fmt: skip

        def save(directory: Path) -> None:
            save_base(directory, model)
            save_head(directory, head)

        return ObjectiveParts(loss_fn, list(head.parameters()), save)


__all__ = [
    "LanguageGroundingObjective",
    "check_grounding_weight",
    "grounded_samples",
    "language_grounding_loss",
]
