"""The base's flow-matching loss on one batch, with language dropout to the deployment prompt,
phrasing noise on the instruction (``policy/prompt_noise.py``) and, for a base trained with committed prefixes, the prefix's positions left out of the loss.

The plain base trainer (``policy/train.py``) minimizes it as it is; the VP-VLA-style baseline
(``baselines/visual_prompt.py``) minimizes it on prompted images plus its grounding loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.flow import (
    drifted_prefix_offsets,
    noisy_actions,
    sample_committed_prefix,
    sample_training_tau,
    velocity_target,
)
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.prompt_noise import with_prompt_noise
from cueflow_rt.policy.tokenizer import WordTokenizer


def choose_instructions(
    batch: Batch, prob: float, generator: torch.Generator, fallback: str | None = None
) -> list[str]:
    """Each sample's instruction, replaced with its deployment prompt with probability ``prob``.

    A sample drawn for replacement that has no ``deploy_instruction`` takes ``fallback``; with
    no fallback either it is an error, not a silent no-op (the feasibility study's adapter
    stayed at 0 % on unseen targets without this replacement)."""
    if prob <= 0:
        return list(batch.instructions)
    draw = torch.rand(batch.size, generator=generator, device=generator.device).tolist()
    out = []
    for u, own, deploy in zip(draw, batch.instructions, batch.deploy_instructions, strict=True):
        if u >= prob:
            out.append(own)
            continue
        generic = deploy if deploy is not None else fallback
        if generic is None:
            raise ValueError(
                "generic-prompt replacement needs each sample's deploy_instruction "
                "(or a fallback prompt); set the probability to 0 to train without it"
            )
        out.append(generic)
    return out


def base_flow_loss(
    model: CueflowVLA,
    tokenizer: WordTokenizer,
    batch: Batch,
    generator: torch.Generator,
    generic_prompt_prob: float = 0.0,
    generic_prompt: str | None = None,
    prompt_noise: float = 0.0,
    prefix_drift: float = 0.0,
    low_tau_share: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``prefix_drift`` (a base trained with committed prefixes): the std of the per-step drift
    that :func:`drifted_prefix_offsets` puts on each sample's prefix; 0 keeps them clean.
    ``low_tau_share``: the share of flow times drawn near the action end
    (:func:`sample_training_tau`)."""
    instructions = choose_instructions(batch, generic_prompt_prob, generator, generic_prompt)
    instructions = with_prompt_noise(instructions, prompt_noise, generator)
    prefix = model.prefix(batch.observation(tokenizer, instructions))
    actions = model.normalize_actions(batch.actions, batch.state)
    noise = torch.randn(actions.shape, generator=generator, device=actions.device)
    tau = sample_training_tau(batch.size, generator, actions.device, low_tau_share)
    weights = model.config.rtc_prefix_delays
    if not weights:
        velocity, _ = model.step(prefix, noisy_actions(actions, noise, tau), tau)
        loss = F.mse_loss(velocity, velocity_target(actions, noise))
        return loss, {"flow": float(loss.detach())}
    delays, committed, tau_bh = sample_committed_prefix(tau, weights, actions.shape[1], generator)
    if prefix_drift > 0:
        h, dim = actions.shape[1], actions.shape[2]
        actions = actions + drifted_prefix_offsets(delays, h, dim, prefix_drift, generator)
    velocity, _ = model.step(prefix, noisy_actions(actions, noise, tau_bh), tau_bh)
    loss = prefix_masked_mse(velocity, velocity_target(actions, noise), committed)
    return loss, {"flow": float(loss.detach()), "prefix_delay": float(delays.float().mean())}


def prefix_masked_mse(
    velocity: torch.Tensor, target: torch.Tensor, committed: torch.Tensor
) -> torch.Tensor:
    """The flow loss over the positions not committed (the prefix is given, not predicted)."""
    keep = (~committed).to(velocity.dtype)[:, :, None]
    squared = (velocity - target) ** 2 * keep
    return squared.sum() / (keep.sum() * velocity.shape[-1]).clamp(min=1.0)


__all__ = ["base_flow_loss", "choose_instructions", "prefix_masked_mse"]
