"""Joint and gripper limits, and Cartesian keep-out boxes, from an arm profile (numpy only).

Commands are held inside the vendor limits less the profile's margin ("safe" limits); feedback is
judged against the vendor limits themselves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.config import ArmProfile, KeepOutBox

__all__ = ["ArmLimits", "KeepOutHit"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class KeepOutHit:
    point: str  # which checked point of the arm (a link origin, a segment sample, the TCP, ...)
    box: str  # which keep-out box it is in
    position: tuple[float, float, float]  # m, base frame


class ArmLimits:
    """Limit checks and clamping for 6 joints + the gripper opening."""

    def __init__(self, profile: ArmProfile) -> None:
        limits = profile.limits
        self.lower: FloatArray = np.asarray(limits.lower, dtype=np.float64)
        self.upper: FloatArray = np.asarray(limits.upper, dtype=np.float64)
        self.safe_lower: FloatArray = limits.safe_lower
        self.safe_upper: FloatArray = limits.safe_upper
        self.gripper_min = profile.gripper.width_min
        self.gripper_max = profile.gripper.width_max
        self.keep_out: tuple[KeepOutBox, ...] = profile.safety.keep_out
        self._box_lower = np.array([b.lower for b in self.keep_out], dtype=np.float64).reshape(
            -1, 3
        )
        self._box_upper = np.array([b.upper for b in self.keep_out], dtype=np.float64).reshape(
            -1, 3
        )

    def violations(self, q: npt.ArrayLike, *, margin: bool = True) -> npt.NDArray[np.bool_]:
        """Per joint: outside the limits (the safe ones with ``margin``), or not finite."""
        q = np.asarray(q, dtype=np.float64)
        lo, hi = (self.safe_lower, self.safe_upper) if margin else (self.lower, self.upper)
        # Written so that NaN counts as a violation (every comparison with NaN is false).
        inside = (q >= lo) & (q <= hi)
        return np.asarray(~inside, dtype=np.bool_)

    def within(self, q: npt.ArrayLike, *, margin: bool = True) -> bool:
        return not bool(np.any(self.violations(q, margin=margin)))

    def clamp(self, q: npt.ArrayLike) -> FloatArray:
        """Into the safe limits. Non-finite input is the caller's error: check it first."""
        return np.clip(np.asarray(q, dtype=np.float64), self.safe_lower, self.safe_upper)

    def clamp_gripper(self, width: float) -> float:
        return float(min(max(width, self.gripper_min), self.gripper_max))

    def keep_out_hits(self, points: npt.ArrayLike, names: Sequence[str]) -> list[KeepOutHit]:
        """Every (point, box) pair with the point inside the box; empty when clear."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(self.keep_out) == 0:
            return []
        # (points, boxes) membership in one vectorised test; a NaN point counts as inside
        # every box, so a broken pose is never reported clear.
        per_axis = ~(p[:, None, :] < self._box_lower) & ~(p[:, None, :] > self._box_upper)
        inside = per_axis[..., 0] & per_axis[..., 1] & per_axis[..., 2]
        if not inside.any():  # the common case, kept cheap for the 200 Hz tick
            return []
        hits = []
        for i, j in zip(*np.nonzero(inside), strict=True):
            x, y, z = (float(v) for v in p[i])
            hits.append(KeepOutHit(names[i], self.keep_out[j].name, (x, y, z)))
        return hits
