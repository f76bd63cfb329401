"""The geometric transform from a camera image to the policy's input image and patch grid.

The cue must sit on the patch where the policy *sees* the object, so the cue is built through the
same transform the policy applies to its image: ``PolicyImageTransform.apply`` is that transform
(use it to make the policy's image), and ``to_policy`` maps pixels through it exactly.

Modes: ``letterbox`` (openpi's resize-with-pad: fit inside, keep aspect, zero pad centred),
``crop`` (fill, keep aspect, centre crop), ``stretch`` (resize each axis). Pixel centres are at
integer coordinates in both images, matching ``cv2.resize``.

A region of interest (``roi``: x, y, width, height in source pixels) cuts the source to a fixed
box before the resize: the policy then sees only that box (a workspace crop of the third-person
view), and every mapping here includes the cut, so a cue built through the transform stays on the
patch where the policy sees the object. The box must have the output's aspect ratio and a whole
number of source pixels per patch, so the cut image fills the output with no padding and each
patch covers the same source pixels in every frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError

FloatArray = npt.NDArray[np.float64]
Mode = Literal["letterbox", "crop", "stretch"]
Roi = tuple[int, int, int, int]  # x, y, width, height in source pixels


class ImageGeometryError(CueflowError, ValueError):
    """A transform that cannot be built as asked (output not whole patches, a bad region of
    interest); nothing is built."""


@dataclass(frozen=True)
class PolicyImageTransform:
    source_width: int
    source_height: int
    width: int = 224
    height: int = 224
    patch_size: int = 14
    mode: Mode = "letterbox"
    roi: Roi | None = None

    def __post_init__(self) -> None:
        if self.width % self.patch_size or self.height % self.patch_size:
            raise ImageGeometryError(f"{self.width}x{self.height} is not a whole number of patches")
        if self.roi is not None:
            check_roi(self.roi, self.source_width, self.source_height, self)

    @property
    def region(self) -> Roi:
        """The part of the source the policy sees (the whole frame without a ``roi``)."""
        return self.roi if self.roi is not None else (0, 0, self.source_width, self.source_height)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the patch grid."""
        return self.height // self.patch_size, self.width // self.patch_size

    @property
    def scale(self) -> tuple[float, float]:
        _, _, region_w, region_h = self.region
        sx = self.width / region_w
        sy = self.height / region_h
        if self.mode == "letterbox":
            s = min(sx, sy)
            return s, s
        if self.mode == "crop":
            s = max(sx, sy)
            return s, s
        return sx, sy

    @property
    def resized_size(self) -> tuple[int, int]:
        """(width, height) of the region after the resize, before pad or crop."""
        sx, sy = self.scale
        if self.mode == "stretch":
            return self.width, self.height
        _, _, region_w, region_h = self.region
        return round(region_w * sx), round(region_h * sy)

    @property
    def offset(self) -> tuple[int, int]:
        """Where the resized image's origin lands in the output (negative when cropped)."""
        rw, rh = self.resized_size
        return (self.width - rw) // 2, (self.height - rh) // 2

    def apply(
        self, image: npt.NDArray[np.generic], interpolation: int = cv2.INTER_AREA
    ) -> npt.NDArray[np.generic]:
        """The policy's view of an image (or of a mask, with ``cv2.INTER_NEAREST``)."""
        if image.shape[0] != self.source_height or image.shape[1] != self.source_width:
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]}, "
                f"transform expects {self.source_width}x{self.source_height}"
            )
        rw, rh = self.resized_size
        x, y, region_w, region_h = self.region
        region = np.asarray(image)[y : y + region_h, x : x + region_w]
        resized = np.asarray(cv2.resize(region, (rw, rh), interpolation=interpolation))
        out = np.zeros((self.height, self.width, *image.shape[2:]), dtype=image.dtype)
        ox, oy = self.offset
        # Paste the overlap of the resized image and the output (pad or crop in one step).
        x0, y0 = max(ox, 0), max(oy, 0)
        x1, y1 = min(ox + rw, self.width), min(oy + rh, self.height)
        out[y0:y1, x0:x1] = resized[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
        return out

    def to_policy(self, points: FloatArray) -> FloatArray:
        """(n, 2) source pixel coordinates -> policy-image pixel coordinates."""
        rw, rh = self.resized_size
        ox, oy = self.offset
        x0, y0, region_w, region_h = self.region
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x = (p[:, 0] - x0 + 0.5) * (rw / region_w) - 0.5 + ox
        y = (p[:, 1] - y0 + 0.5) * (rh / region_h) - 0.5 + oy
        return np.stack([x, y], axis=1)

    def to_patch(self, points: FloatArray) -> FloatArray:
        """(n, 2) source pixels -> continuous patch coordinates (col, row); patch (r, c) has its
        centre at (c, r) and spans [c - 0.5, c + 0.5)."""
        return (self.to_policy(points) + 0.5) / self.patch_size - 0.5

    def patch_index(self, point: tuple[float, float]) -> tuple[int, int]:
        """(row, col) of the patch containing a source pixel."""
        col, row = self.to_patch(np.array([point]))[0]
        return int(np.floor(row + 0.5)), int(np.floor(col + 0.5))


def check_roi(roi: Roi, source_width: int, source_height: int, out: PolicyImageTransform) -> None:
    """ImageGeometryError unless ``roi`` is whole pixels inside the source, has the output's
    aspect ratio (no padding) and a whole number of source pixels per output patch."""
    if len(roi) != 4 or not all(isinstance(v, int) for v in roi):
        raise ImageGeometryError(f"roi {roi!r}: expected four integers x, y, width, height")
    x, y, w, h = roi
    if w <= 0 or h <= 0:
        raise ImageGeometryError(f"roi {roi}: width and height must be positive")
    if x < 0 or y < 0 or x + w > source_width or y + h > source_height:
        raise ImageGeometryError(
            f"roi {roi} reaches outside the {source_width}x{source_height} frame"
        )
    if w * out.height != h * out.width:
        raise ImageGeometryError(
            f"roi {roi}: {w}x{h} does not have the {out.width}x{out.height} output's aspect "
            "ratio (the cut would need padding)"
        )
    rows, cols = out.grid_shape
    if w % cols or h % rows:
        raise ImageGeometryError(
            f"roi {roi}: {w}x{h} source pixels are not a whole number per patch of the "
            f"{cols}x{rows} patch grid"
        )
