"""Spatial-shift negatives in torch, batched (paper §3.3 and its commented-out rule).

Each negative translates the cue by (dr, dc) patches, each axis a signed magnitude from
+-{3..7} by default, zero padded; a shift that would move the peak off the grid is not drawn (the
paper resamples it; drawing uniformly among the valid shifts of each axis is the same
distribution). ``cueflow_rt.grounding.cue.spatial_shift_negatives`` is the per-cue numpy version
of the paper's whole-patch rule for dataset writers; this one runs inside the training step.

Magnitudes may be fractions of a patch (``cueflow train adapter --shift-magnitudes 0.5 1 2``):
hard negatives a bag's width away, where the paper's are a third of the image away. A
fractional shift interpolates linearly between the two whole-patch shifts around it and is then
scaled back to the cue's own peak, so that a negative cannot be told from a positive by its
peak height (every Gaussian cue peaks at exactly 1). Interpolation suits the smooth ``gaussian``
format; binary and box cues stay on whole patches.
"""

from __future__ import annotations

import math

import torch

from cueflow_rt.policy.errors import AugmentConfigError

SHIFT_MAGNITUDES: tuple[float, ...] = (3, 4, 5, 6, 7)


def check_shift_magnitudes(magnitudes: tuple[float, ...]) -> None:
    if not magnitudes or any(not math.isfinite(m) or m <= 0 for m in magnitudes):
        raise AugmentConfigError(f"shift magnitudes must be positive patches, got {magnitudes}")


def shift_negatives(
    cue: torch.Tensor,
    k: int,
    generator: torch.Generator | None = None,
    magnitudes: tuple[float, ...] = SHIFT_MAGNITUDES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """cue (B, rows, cols) -> (negatives (B, k, rows, cols), valid (B, k) bool).

    A negative is invalid (and must be left out of the loss) when its cue has no peak (the
    zero cue) or no allowed shift keeps the peak on the grid."""
    check_shift_magnitudes(magnitudes)
    b, rows, cols = cue.shape
    device = cue.device
    signed = torch.tensor(
        [s * float(m) for m in magnitudes for s in (-1, 1)], device=device, dtype=cue.dtype
    )
    flat = cue.flatten(1)
    peak = flat.argmax(dim=1)
    pr, pc = peak // cols, peak % cols
    peak_value = flat.amax(dim=1)

    def draw(p: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        moved = p[:, None].to(cue.dtype) + signed[None]
        ok = (moved >= 0) & (moved <= size - 1)  # (B, S)
        weights = ok.to(torch.float32) + 1e-12  # an all-invalid row still draws (marked invalid)
        idx = torch.multinomial(weights, k, replacement=True, generator=generator)
        return signed[idx], ok.any(dim=1)

    dr, ok_r = draw(pr, rows)
    dc, ok_c = draw(pc, cols)
    valid = ((peak_value > 0) & ok_r & ok_c)[:, None].expand(b, k)
    if all(float(m).is_integer() for m in magnitudes):
        return _translate_whole(cue, dr.long(), dc.long()), valid
    out = _translate(cue, dr, dc)
    scale = peak_value[:, None] / out.flatten(2).amax(dim=2).clamp_min(1e-12)
    return out * scale[:, :, None, None], valid


def _translate(cue: torch.Tensor, dr: torch.Tensor, dc: torch.Tensor) -> torch.Tensor:
    """cue (B, rows, cols) moved by (dr, dc) (B, k) patches, bilinear, zero outside."""
    out = torch.zeros((*dr.shape, *cue.shape[1:]), dtype=cue.dtype, device=cue.device)
    r0, c0 = torch.floor(dr), torch.floor(dc)
    wr, wc = dr - r0, dc - c0
    for ir, w_row in ((0, 1.0 - wr), (1, wr)):
        for ic, w_col in ((0, 1.0 - wc), (1, wc)):
            whole = _translate_whole(cue, (r0 + ir).long(), (c0 + ic).long())
            out = out + (w_row * w_col)[:, :, None, None] * whole
    return out


def _translate_whole(cue: torch.Tensor, dr: torch.Tensor, dc: torch.Tensor) -> torch.Tensor:
    b, rows, cols = cue.shape
    k = dr.shape[1]
    device = cue.device
    r = torch.arange(rows, device=device)[None, None, :, None] - dr[:, :, None, None]
    c = torch.arange(cols, device=device)[None, None, None, :] - dc[:, :, None, None]
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    src = r.clamp(0, rows - 1) * cols + c.clamp(0, cols - 1)  # (B, k, rows, cols)
    flat = cue.flatten(1)[:, None, :].expand(b, k, rows * cols)
    out = torch.gather(flat, 2, src.flatten(2)).view(b, k, rows, cols)
    return out * inside.to(cue.dtype)
