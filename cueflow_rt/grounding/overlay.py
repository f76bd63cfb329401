"""A picture of a grounding result for people: the mask, its box, the centroid and the cue."""

from __future__ import annotations

import cv2
import numpy as np

from cueflow_rt.grounding.cue import Cue
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import (
    Ambiguous,
    Grounded,
    GroundingResult,
    NotFound,
    RgbImage,
    TargetMask,
)


def cue_in_image(transform: PolicyImageTransform, cue: Cue) -> np.ndarray:
    """The cue sampled back at every source pixel (bilinear between patch centres)."""
    h, w = transform.source_height, transform.source_width
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    patch = transform.to_patch(np.stack([xs.ravel(), ys.ravel()], axis=1))
    map_x = patch[:, 0].reshape(h, w).astype(np.float32)
    map_y = patch[:, 1].reshape(h, w).astype(np.float32)
    return cv2.remap(cue, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _tint(image: RgbImage, mask: np.ndarray, colour: tuple[int, int, int], alpha: float) -> None:
    image[mask] = (image[mask] * (1 - alpha) + np.asarray(colour) * alpha).astype(np.uint8)


def _outline(image: RgbImage, target: TargetMask, colour: tuple[int, int, int]) -> None:
    x0, y0, x1, y1 = target.box
    cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), colour, 2)
    cv2.putText(
        image,
        f"{target.label} {target.score:.2f}",
        (x0, max(12, y0 - 6)),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        colour,
        1,
        cv2.LINE_AA,
    )


def draw_overlay(
    image: RgbImage,
    result: GroundingResult,
    transform: PolicyImageTransform | None = None,
    cue: Cue | None = None,
    title: str = "",
) -> RgbImage:
    out = image.copy()
    match result:
        case Grounded(target=target, others=others):
            for other in others:
                _outline(out, other, (160, 160, 160))
            if cue is not None and transform is not None:
                heat = cue_in_image(transform, cue)
                # The paper's picture: a red heatmap over the image.
                alpha = (0.6 * np.clip(heat, 0, 1))[..., None]
                alpha[alpha < 0.01] = 0.0  # no faint contour where the tail rounds to a level
                blended = out * (1 - alpha) + np.array([255, 0, 0]) * alpha
                out = np.rint(blended).astype(np.uint8)
            _tint(out, target.mask, (255, 0, 255), 0.35)
            _outline(out, target, (255, 0, 255))
            cx, cy = target.centroid
            cv2.drawMarker(out, (round(cx), round(cy)), (255, 255, 0), cv2.MARKER_CROSS, 16, 2)
            status = f"grounded: {target.label}"
        case Ambiguous(candidates=candidates, reason=reason):
            for c in candidates:
                _tint(out, c.mask, (255, 200, 0), 0.35)
                _outline(out, c, (255, 200, 0))
            status = f"ambiguous: {reason}"
        case NotFound(reason=reason):
            status = f"not found: {reason}"
    lines = [t for t in (title, status) if t]
    for i, line in enumerate(lines):
        y = 24 + 24 * i
        # White text on a dark band (a thicker "outline" stroke would shift Hershey glyphs).
        (tw, th), base = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)
        cv2.rectangle(out, (6, y - th - 5), (14 + tw, y + base + 3), (0, 0, 0), -1)
        cv2.putText(
            out, line, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
        )
    return out
