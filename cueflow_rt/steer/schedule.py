"""Steering strength per chunk from the rollout's phase (the paper's failure case 2).

A constant strength keeps modulating at full force near contact, where precise actions matter,
and overshoots. :class:`PhaseSchedule` lowers the strength as the gripper closes in on the cue
target: full strength while far (the adapter decides *which* object to approach), a floor when
within grasping distance (the base's own fine manipulation takes over). Distances are in the
units the caller uses for both points (metres for a deprojected target; patches or pixels for
image-plane positions). :class:`ConstantStrength` is the comparison the evaluation runs against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt


class StrengthSchedule(Protocol):
    def __call__(
        self, gripper_position: npt.ArrayLike, target_position: npt.ArrayLike
    ) -> float: ...


@dataclass(frozen=True)
class ConstantStrength:
    strength: float = 1.0

    def __call__(self, gripper_position: npt.ArrayLike, target_position: npt.ArrayLike) -> float:
        return self.strength


@dataclass(frozen=True)
class PhaseSchedule:
    near: float = 0.03  # at or below: min_strength (grasping distance, metres by default)
    far: float = 0.15  # at or beyond: max_strength
    min_strength: float = 0.3
    max_strength: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.near < self.far:
            raise ValueError("need 0 <= near < far")
        if not 0 <= self.min_strength <= self.max_strength:
            raise ValueError("need 0 <= min_strength <= max_strength")

    def strength_at(self, distance: float) -> float:
        """Smoothstep from min to max strength between ``near`` and ``far``: monotone, flat at
        both ends, so small distance noise near contact barely moves the strength."""
        u = float(np.clip((distance - self.near) / (self.far - self.near), 0.0, 1.0))
        smooth = u * u * (3.0 - 2.0 * u)
        return self.min_strength + (self.max_strength - self.min_strength) * smooth

    def __call__(self, gripper_position: npt.ArrayLike, target_position: npt.ArrayLike) -> float:
        g = np.asarray(gripper_position, dtype=np.float64)
        t = np.asarray(target_position, dtype=np.float64)
        if g.shape != t.shape:
            raise ValueError(f"positions of different shapes: {g.shape} vs {t.shape}")
        return self.strength_at(float(np.linalg.norm(g - t)))


def batch_strength(
    schedule: StrengthSchedule,
    gripper_positions: npt.ArrayLike,
    target_positions: npt.ArrayLike,
) -> npt.NDArray[np.float32]:
    """(B,) strengths for a batch of chunks (rows of the two position arrays)."""
    g = np.asarray(gripper_positions, dtype=np.float64)
    t = np.asarray(target_positions, dtype=np.float64)
    return np.array([schedule(gi, ti) for gi, ti in zip(g, t, strict=True)], dtype=np.float32)
