"""The grounding interface: one protocol, typed outcomes.

A backend gets the full-resolution first frame (RGB, uint8, H x W x 3) and the parsed target and
returns exactly one of ``Grounded`` (a mask, its box and a score), ``NotFound`` or ``Ambiguous``.
The runtime acts on the type (ground, ask again, refuse) with ``match``; a backend never raises
for a scene it cannot resolve and never invents a cue.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.instruction import TargetSpec

BoolMask = npt.NDArray[np.bool_]
RgbImage = npt.NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class TargetMask:
    """A candidate object: its pixel mask at the input image's resolution, the tight box
    ``(x0, y0, x1, y1)`` (exclusive ends), a score in [0, 1], and what the backend saw."""

    mask: BoolMask
    box: tuple[int, int, int, int]
    score: float
    label: str

    @staticmethod
    def from_mask(mask: BoolMask, score: float, label: str) -> TargetMask:
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        if len(rows) == 0:
            raise ValueError("an empty mask is not a target")
        box = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        return TargetMask(mask, box, float(score), label)

    @property
    def area(self) -> int:
        return int(self.mask.sum())

    @property
    def centroid(self) -> tuple[float, float]:
        """Mask centroid (x, y) in pixel coordinates (pixel centres at integers)."""
        x0, y0, x1, y1 = self.box
        ys, xs = np.nonzero(self.mask[y0:y1, x0:x1])
        return float(xs.mean()) + x0, float(ys.mean()) + y0


@dataclass(frozen=True)
class Grounded:
    target: TargetMask
    others: tuple[TargetMask, ...] = ()  # weaker candidates, for overlays and logs
    backend: str = ""


@dataclass(frozen=True)
class NotFound:
    reason: str
    backend: str = ""
    # Things that might be the target but are partly hidden (a tag whose digits an occluder
    # cuts): when > 0, clearing the view (moving the arm away) and looking again may find it.
    hidden_candidates: int = 0


@dataclass(frozen=True)
class Ambiguous:
    candidates: tuple[TargetMask, ...]
    reason: str
    backend: str = ""


GroundingResult = Grounded | NotFound | Ambiguous


class GroundingBackend(Protocol):
    """Finds the target of an instruction in one image."""

    @property
    def name(self) -> str: ...

    @property
    def is_oracle(self) -> bool:
        """True for backends that read the simulator instead of pixels (label such rows)."""
        ...

    def ground(self, image: RgbImage, target: TargetSpec) -> GroundingResult: ...
