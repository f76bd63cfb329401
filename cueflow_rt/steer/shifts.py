"""Spatial-shift negatives in torch, batched (paper §3.3 and its commented-out rule).

Each negative translates the cue by (dr, dc) whole patches, each axis a signed magnitude from
+-{3..7}, zero padded; a shift that would move the peak off the grid is not drawn (the paper
resamples it; drawing uniformly among the valid shifts of each axis is the same distribution).
``cueflow_rt.grounding.cue.spatial_shift_negatives`` is the per-cue numpy version of the same
rule for dataset writers; this one runs inside the training step on the batch.
"""

from __future__ import annotations

import torch

SHIFT_MAGNITUDES: tuple[int, ...] = (3, 4, 5, 6, 7)


def shift_negatives(
    cue: torch.Tensor,
    k: int,
    generator: torch.Generator | None = None,
    magnitudes: tuple[int, ...] = SHIFT_MAGNITUDES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """cue (B, rows, cols) -> (negatives (B, k, rows, cols), valid (B, k) bool).

    A negative is invalid (and must be left out of the loss) when its cue has no peak (the
    zero cue) or no allowed shift keeps the peak on the grid."""
    b, rows, cols = cue.shape
    device = cue.device
    signed = torch.tensor([s * m for m in magnitudes for s in (-1, 1)], device=device)
    peak = cue.flatten(1).argmax(dim=1)
    pr, pc = peak // cols, peak % cols
    has_peak = cue.flatten(1).amax(dim=1) > 0

    def draw(p: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        ok = ((p[:, None] + signed[None]) >= 0) & ((p[:, None] + signed[None]) < size)  # (B, S)
        weights = ok.to(torch.float32) + 1e-12  # an all-invalid row still draws (marked invalid)
        idx = torch.multinomial(weights, k, replacement=True, generator=generator)
        return signed[idx], ok.any(dim=1)

    dr, ok_r = draw(pr, rows)
    dc, ok_c = draw(pc, cols)
    valid = (has_peak & ok_r & ok_c)[:, None].expand(b, k)
    r = torch.arange(rows, device=device)[None, None, :, None] - dr[:, :, None, None]
    c = torch.arange(cols, device=device)[None, None, None, :] - dc[:, :, None, None]
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    src = r.clamp(0, rows - 1) * cols + c.clamp(0, cols - 1)  # (B, k, rows, cols)
    flat = cue.flatten(1)[:, None, :].expand(b, k, rows * cols)
    out = torch.gather(flat, 2, src.flatten(2)).view(b, k, rows, cols)
    return out * inside.to(cue.dtype), valid
