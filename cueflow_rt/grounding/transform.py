"""The geometric transform from a camera image to the policy's input image and patch grid.

The cue must sit on the patch where the policy *sees* the object, so the cue is built through the
same transform the policy applies to its image: ``PolicyImageTransform.apply`` is that transform
(use it to make the policy's image), and ``to_policy`` maps pixels through it exactly.

Modes: ``letterbox`` (openpi's resize-with-pad: fit inside, keep aspect, zero pad centred),
``crop`` (fill, keep aspect, centre crop), ``stretch`` (resize each axis). Pixel centres are at
integer coordinates in both images, matching ``cv2.resize``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Mode = Literal["letterbox", "crop", "stretch"]


@dataclass(frozen=True)
class PolicyImageTransform:
    source_width: int
    source_height: int
    width: int = 224
    height: int = 224
    patch_size: int = 14
    mode: Mode = "letterbox"

    def __post_init__(self) -> None:
        if self.width % self.patch_size or self.height % self.patch_size:
            raise ValueError(f"{self.width}x{self.height} is not a whole number of patches")

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the patch grid."""
        return self.height // self.patch_size, self.width // self.patch_size

    @property
    def scale(self) -> tuple[float, float]:
        sx = self.width / self.source_width
        sy = self.height / self.source_height
        if self.mode == "letterbox":
            s = min(sx, sy)
            return s, s
        if self.mode == "crop":
            s = max(sx, sy)
            return s, s
        return sx, sy

    @property
    def resized_size(self) -> tuple[int, int]:
        """(width, height) of the image after the resize, before pad or crop."""
        sx, sy = self.scale
        if self.mode == "stretch":
            return self.width, self.height
        return round(self.source_width * sx), round(self.source_height * sy)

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
        resized = np.asarray(cv2.resize(np.asarray(image), (rw, rh), interpolation=interpolation))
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
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x = (p[:, 0] + 0.5) * (rw / self.source_width) - 0.5 + ox
        y = (p[:, 1] + 0.5) * (rh / self.source_height) - 0.5 + oy
        return np.stack([x, y], axis=1)

    def to_patch(self, points: FloatArray) -> FloatArray:
        """(n, 2) source pixels -> continuous patch coordinates (col, row); patch (r, c) has its
        centre at (c, r) and spans [c - 0.5, c + 0.5)."""
        return (self.to_policy(points) + 0.5) / self.patch_size - 0.5

    def patch_index(self, point: tuple[float, float]) -> tuple[int, int]:
        """(row, col) of the patch containing a source pixel."""
        col, row = self.to_patch(np.array([point]))[0]
        return int(np.floor(row + 0.5)), int(np.floor(col + 0.5))
