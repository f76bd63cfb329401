"""The adapter's losses (paper §3.3, Eqs. 3-6).

L = L_flow + lambda_sp L_sp + lambda_res L_res + lambda_reg L_reg, defaults 0.05 / 0.05 / 0.01.

The contrastive temperature is ``temperature`` here, never ``tau``: tau is flow time.

In-batch negatives must not be positives in disguise: frames of one episode share one cue, and
a swapped sample carries another sample's cue. ``same_target_mask`` marks every pair (i, j),
i != j, whose cues are equal or whose episodes are the same; those pairs are removed from the
InfoNCE denominators (their logits become -inf), so a batch may hold several frames of an
episode without teaching the encoder to tell identical cues apart.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812


def same_target_mask(
    cue: torch.Tensor, episode: torch.Tensor | None = None, atol: float = 1e-6
) -> torch.Tensor:
    """(B, B) bool, True for i != j that share a cue (within ``atol``) or an episode."""
    flat = cue.flatten(1)
    same = torch.cdist(flat, flat, p=float("inf")) <= atol
    if episode is not None:
        same = same | (episode[:, None] == episode[None, :])
    eye = torch.eye(len(cue), dtype=torch.bool, device=cue.device)
    return same & ~eye


def info_nce(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    temperature: float,
    exclude: torch.Tensor | None = None,
    extra_negatives: torch.Tensor | None = None,
    extra_valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over i of -log softmax: anchor_i . positive_i against anchor_i . positive_j (all j,
    minus ``exclude``d pairs) and anchor_i . extra_negatives[i, k] (where ``extra_valid``).

    anchor, positive (B, P); extra_negatives (B, K, P); exclude (B, B); extra_valid (B, K)."""
    logits = anchor @ positive.T / temperature
    if exclude is not None:
        logits = logits.masked_fill(exclude, float("-inf"))
    if extra_negatives is not None:
        extra = torch.einsum("bp,bkp->bk", anchor, extra_negatives) / temperature
        if extra_valid is not None:
            extra = extra.masked_fill(~extra_valid, float("-inf"))
        logits = torch.cat([logits, extra], dim=1)
    target = torch.arange(len(anchor), device=anchor.device)
    return F.cross_entropy(logits, target)


def spatial_contrastive_loss(
    z_action: torch.Tensor,
    z_cue: torch.Tensor,
    z_shifted: torch.Tensor,
    temperature: float,
    exclude: torch.Tensor | None = None,
    shifted_valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_sp (Eq. 3): z_a^i against z_c^j in the batch and K spatial-shift negatives of cue i."""
    return info_nce(z_action, z_cue, temperature, exclude, z_shifted, shifted_valid)


def residual_contrastive_loss(
    z_action: torch.Tensor,
    z_residual: torch.Tensor,
    temperature: float,
    exclude: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_res (Eq. 4): z_a^i against the in-batch residual cues z_res^j."""
    return info_nce(z_action, z_residual, temperature, exclude)


def modulation_regularizer(gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """L_reg (Eq. 5): ||gamma||^2 + ||beta||^2 over the action dims, averaged over the batch (and
    over chunk positions for the per-position form, so both forms are on one scale)."""
    return (gamma.square().sum(-1) + beta.square().sum(-1)).mean()


def steered_velocity(v: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """v * (1 + gamma) + beta; (B, D) modulation broadcasts over the chunk."""
    if gamma.dim() == 2:
        gamma, beta = gamma[:, None, :], beta[:, None, :]
    return v * (1.0 + gamma) + beta


def flow_loss(v_steered: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_flow: the base's flow-matching objective on the steered velocity."""
    return F.mse_loss(v_steered, target)


def derangement(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """A permutation without fixed points (a random cyclic shift), n >= 2."""
    if n < 2:
        raise ValueError("need two samples to shuffle")
    device = generator.device if generator is not None else torch.device("cpu")
    shift = int(torch.randint(1, n, (1,), generator=generator, device=device))
    return (torch.arange(n, device=device) + shift) % n
