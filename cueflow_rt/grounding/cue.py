"""Mask -> spatial cue on the policy's patch grid (paper §3.2), and the spatial-shift negatives of
the contrastive adapter loss (§3.3).

Every cue is a float32 (rows, cols) array on the grid of a ``PolicyImageTransform``. Formats (the
paper's cue-format ablation): ``gaussian`` (default; peak 1 at the mask centroid), ``binary``
(the silhouette at patch resolution), ``bbox`` (the patches under the box). The zero cue means
"no target" (the adapter's residual term E(h) - E(0), and the end-of-task signal).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import BoolMask

Cue = npt.NDArray[np.float32]
CueFormat = Literal["gaussian", "binary", "bbox"]

# Shifts of the paper's spatial-shift negatives: each axis moves by +-3..+-7 patches.
SHIFT_MAGNITUDES: tuple[int, ...] = (3, 4, 5, 6, 7)
# K, the number of negatives per positive. The paper does not state it; 8 gives as many
# shifted cues as there are neighbouring directions and costs little next to a batch of 32+.
DEFAULT_NEGATIVES = 8


@dataclass(frozen=True)
class CueConfig:
    format: CueFormat = "gaussian"
    sigma_patches: float = 1.0  # Gaussian standard deviation, in patches
    binary_coverage: float = 0.25  # a patch is on when this much of it is mask


def zero_cue(transform: PolicyImageTransform) -> Cue:
    return np.zeros(transform.grid_shape, dtype=np.float32)


def gaussian_cue(
    transform: PolicyImageTransform, centroid_xy: tuple[float, float], sigma_patches: float = 1.0
) -> Cue:
    """A Gaussian with peak 1 at the centroid (source pixels), on the patch grid."""
    if sigma_patches <= 0:
        raise ValueError("sigma must be positive")
    col, row = transform.to_patch(np.array([centroid_xy]))[0]
    rows, cols = transform.grid_shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    d2 = (rr - row) ** 2 + (cc - col) ** 2
    heat = np.exp(-d2 / (2.0 * sigma_patches**2))
    # Peak exactly 1 on the centroid's patch even when the centroid is off a patch centre.
    return np.asarray(heat / heat.max(), dtype=np.float32)


def _patch_coverage(transform: PolicyImageTransform, mask: BoolMask) -> npt.NDArray[np.float64]:
    in_view = transform.apply(mask.astype(np.float32), interpolation=cv2.INTER_AREA)
    rows, cols = transform.grid_shape
    p = transform.patch_size
    coverage = np.asarray(in_view, dtype=np.float64).reshape(rows, p, cols, p).mean(axis=(1, 3))
    return np.asarray(coverage, dtype=np.float64)


def binary_cue(transform: PolicyImageTransform, mask: BoolMask, coverage: float = 0.25) -> Cue:
    """The mask at patch resolution; the centroid's patch is always on, so a small object never
    vanishes."""
    cue = (_patch_coverage(transform, mask) >= coverage).astype(np.float32)
    ys, xs = np.nonzero(mask)
    if len(xs):
        r, c = transform.patch_index((float(xs.mean()), float(ys.mean())))
        if 0 <= r < cue.shape[0] and 0 <= c < cue.shape[1]:
            cue[r, c] = 1.0
    return cue


def bbox_cue(transform: PolicyImageTransform, box: tuple[int, int, int, int]) -> Cue:
    """Ones on every patch the box (x0, y0, x1, y1, exclusive ends) overlaps."""
    x0, y0, x1, y1 = box
    corners = transform.to_patch(np.array([[x0 - 0.5, y0 - 0.5], [x1 - 0.5, y1 - 0.5]]))
    rows, cols = transform.grid_shape
    c0 = int(np.clip(np.floor(corners[0, 0] + 0.5), 0, cols - 1))
    r0 = int(np.clip(np.floor(corners[0, 1] + 0.5), 0, rows - 1))
    c1 = int(np.clip(np.ceil(corners[1, 0] + 0.5) - 1, 0, cols - 1))
    r1 = int(np.clip(np.ceil(corners[1, 1] + 0.5) - 1, 0, rows - 1))
    cue = zero_cue(transform)
    cue[r0 : r1 + 1, c0 : c1 + 1] = 1.0
    return cue


def make_cue(
    transform: PolicyImageTransform, mask: BoolMask, config: CueConfig | None = None
) -> Cue:
    cfg = config or CueConfig()
    if mask.shape != (transform.source_height, transform.source_width):
        raise ValueError(f"mask is {mask.shape}, transform expects the source image size")
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("an empty mask has no cue; use zero_cue for 'no target'")
    if cfg.format == "gaussian":
        return gaussian_cue(transform, (float(xs.mean()), float(ys.mean())), cfg.sigma_patches)
    if cfg.format == "binary":
        return binary_cue(transform, mask, cfg.binary_coverage)
    box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    return bbox_cue(transform, box)


def shift_cue(cue: Cue, d_row: int, d_col: int) -> Cue:
    """Translate by whole patches with zero padding (content moved off the grid is dropped)."""
    rows, cols = cue.shape
    out = np.zeros_like(cue)
    src_r = slice(max(0, -d_row), min(rows, rows - d_row))
    src_c = slice(max(0, -d_col), min(cols, cols - d_col))
    dst_r = slice(max(0, d_row), min(rows, rows + d_row))
    dst_c = slice(max(0, d_col), min(cols, cols + d_col))
    out[dst_r, dst_c] = cue[src_r, src_c]
    return out


def spatial_shift_negatives(
    cue: Cue,
    rng: np.random.Generator,
    k: int = DEFAULT_NEGATIVES,
    magnitudes: tuple[int, ...] = SHIFT_MAGNITUDES,
    max_tries: int = 1000,
) -> npt.NDArray[np.float32]:
    """K shifted copies (k, rows, cols) of a cue: each axis moves by a signed magnitude drawn from
    ``magnitudes``; a draw that would move the peak off the grid is drawn again. Raises when no
    allowed shift keeps the peak on the grid (a grid smaller than the shifts)."""
    rows, cols = cue.shape
    if not np.any(cue):
        raise ValueError("the zero cue has no peak to shift")
    pr, pc = np.unravel_index(int(np.argmax(cue)), cue.shape)
    signed = np.array([s * m for m in magnitudes for s in (-1, 1)])
    ok_r = signed[(pr + signed >= 0) & (pr + signed < rows)]
    ok_c = signed[(pc + signed >= 0) & (pc + signed < cols)]
    if len(ok_r) == 0 or len(ok_c) == 0:
        raise ValueError(f"no shift in +-{magnitudes} keeps the peak ({pr}, {pc}) on the grid")
    out = np.empty((k, rows, cols), dtype=np.float32)
    n = 0
    for _ in range(max_tries):
        dr, dc = int(rng.choice(signed)), int(rng.choice(signed))
        if not (0 <= pr + dr < rows and 0 <= pc + dc < cols):
            continue  # the paper's rule: resample when the peak would leave the grid
        out[n] = shift_cue(cue, dr, dc)
        n += 1
        if n == k:
            return out
    raise RuntimeError("could not draw enough valid shifts")  # unreachable with valid shifts
