"""The adapter's training objective on one batch, given the frozen base's outputs.

The base's velocity and feature come in already computed (under no_grad); only the adapter's
parameters receive gradients. The returned metrics include the diagnostic ``sp_shuffled``: L_sp
with the action feature shuffled across the batch (a derangement). If it is no higher than
``sp``, z_a does not use the feature and L_sp is being solved from E(h) alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cueflow_rt.policy.flow_loss import prefix_masked_mse
from cueflow_rt.steer.adapter import CueAdapter, CueContext
from cueflow_rt.steer.losses import (
    derangement,
    flow_loss,
    modulation_regularizer,
    residual_contrastive_loss,
    same_target_mask,
    spatial_contrastive_loss,
    steered_velocity,
)
from cueflow_rt.steer.shifts import SHIFT_MAGNITUDES, shift_negatives


@dataclass(frozen=True)
class LossWeights:
    """The paper's defaults (lambda_sp = lambda_res = 0.05, lambda_reg = 0.01)."""

    sp: float = 0.05
    res: float = 0.05
    reg: float = 0.01


@dataclass(frozen=True)
class ContrastiveConfig:
    temperature: float = 0.1  # InfoNCE softmax temperature (not flow time)
    num_shift_negatives: int = 8  # K; the paper does not state it
    shift_magnitudes: tuple[float, ...] = SHIFT_MAGNITUDES  # patches per axis
    mask_same_target: bool = True  # drop equal-cue / same-episode pairs from the negatives


def adapter_objective(
    adapter: CueAdapter,
    *,
    velocity: torch.Tensor,
    feature: torch.Tensor,
    tau: torch.Tensor,
    target: torch.Tensor,
    cue: torch.Tensor,
    episode: torch.Tensor | None,
    weights: LossWeights = LossWeights(),
    contrastive: ContrastiveConfig = ContrastiveConfig(),
    generator: torch.Generator | None = None,
    diagnose: bool = True,
    committed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``committed`` (B, H) bool: positions given to the base as a clean prefix (training-time
    real-time chunking). Sampling leaves them as they are and does not modulate them, so
    L_flow leaves them out."""
    context = adapter.prepare(cue)
    gamma, beta = adapter.modulation(context, feature, tau)
    steered = steered_velocity(velocity, gamma, beta)
    if committed is None:
        l_flow = flow_loss(steered, target)
    else:
        l_flow = prefix_masked_mse(steered, target, committed)
    l_reg = modulation_regularizer(gamma, beta)
    total = l_flow + weights.reg * l_reg
    metrics = {"flow": float(l_flow.detach()), "reg": float(l_reg.detach())}
    if weights.sp > 0 or weights.res > 0:
        terms = contrastive_terms(
            adapter, context, feature, cue, episode, contrastive, generator, diagnose
        )
        total = total + weights.sp * terms["sp"] + weights.res * terms["res"]
        metrics.update({k: float(v.detach()) for k, v in terms.items()})
    metrics["total"] = float(total.detach())
    return total, metrics


def contrastive_terms(
    adapter: CueAdapter,
    context: CueContext,
    feature: torch.Tensor,
    cue: torch.Tensor,
    episode: torch.Tensor | None,
    config: ContrastiveConfig = ContrastiveConfig(),
    generator: torch.Generator | None = None,
    diagnose: bool = True,
) -> dict[str, torch.Tensor]:
    """L_sp, L_res and (when ``diagnose``) the shuffled-feature L_sp, as tensors."""
    t = config.temperature
    exclude = same_target_mask(cue, episode) if config.mask_same_target else None
    z_a = adapter.z_action(feature, context.encoded)
    z_c = adapter.z_cue(context.encoded)
    shifted, valid = shift_negatives(
        cue, config.num_shift_negatives, generator, config.shift_magnitudes
    )
    b, k = shifted.shape[:2]
    z_neg = adapter.z_cue(adapter.encoder(shifted.flatten(0, 1))).view(b, k, -1)
    out = {
        "sp": spatial_contrastive_loss(z_a, z_c, z_neg, t, exclude, valid),
        "res": residual_contrastive_loss(z_a, adapter.z_residual(context), t, exclude),
    }
    if diagnose and b >= 2:
        with torch.no_grad():
            perm = derangement(b, generator)
            z_shuffled = adapter.z_action(feature[perm], context.encoded)
            out["sp_shuffled"] = spatial_contrastive_loss(z_shuffled, z_c, z_neg, t, exclude, valid)
    return out
