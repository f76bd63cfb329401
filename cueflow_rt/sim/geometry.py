"""Rigid transforms and the convex shapes the scene is built from.

Everything is in metres, in the world frame, which is the arm's base frame: x forward (towards the
bags), y to the arm's left, z up, the table top at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform: ``p_world = rotation @ p_local + position``."""

    rotation: Array  # (3, 3)
    position: Array  # (3,)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_xyz_yaw(x: float, y: float, z: float, yaw: float) -> Pose:
        return Pose(rot_z(yaw), np.array([x, y, z], dtype=np.float64))

    @staticmethod
    def from_matrix(matrix: Array) -> Pose:
        m = np.asarray(matrix, dtype=np.float64)
        return Pose(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> Array:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    def apply(self, points: Array) -> Array:
        """Maps (n, 3) local points into this pose's parent frame."""
        return np.asarray(points) @ self.rotation.T + self.position

    def compose(self, other: Pose) -> Pose:
        """``self * other``: ``other`` is expressed in ``self``'s frame."""
        return Pose(self.rotation @ other.rotation, self.rotation @ other.position + self.position)

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(rt, -rt @ self.position)

    def translated(self, delta: Array) -> Pose:
        return Pose(self.rotation, self.position + np.asarray(delta, dtype=np.float64))


def rot_x(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye: Array, target: Array, up: Array | None = None) -> Pose:
    """Camera-to-world pose in the OpenCV convention (x right, y down, z forward)."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    world_up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    right = np.cross(forward, world_up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return Pose(np.stack([right, down, forward], axis=1), eye)


# A unit cube centred on the origin; faces listed counter-clockwise seen from outside, so the
# outward normal is (v1 - v0) x (v2 - v0).
_CUBE_VERTICES = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64
)
_CUBE_FACES = np.array(
    [
        [0, 2, 3, 1],  # -z (bottom)
        [4, 5, 7, 6],  # +z (top)
        [0, 1, 5, 4],  # -y
        [2, 6, 7, 3],  # +y
        [0, 4, 6, 2],  # -x
        [1, 3, 7, 5],  # +x
    ]
)
FACE_NAMES = ("bottom", "top", "-y", "+y", "-x", "+x")


@dataclass(frozen=True, eq=False)
class Cuboid:
    """An axis-aligned box in its own frame, centred at ``centre`` (local), of ``size`` (dx, dy, dz)."""

    size: tuple[float, float, float]
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def vertices(self) -> Array:
        return np.asarray(_CUBE_VERTICES * np.asarray(self.size) + np.asarray(self.centre))

    @staticmethod
    def faces() -> npt.NDArray[np.int64]:
        return _CUBE_FACES


def rpy_matrix(roll: float, pitch: float, yaw: float) -> Array:
    """URDF fixed-axis roll-pitch-yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def small_rotation(rotvec: Array) -> Array:
    """Rotation matrix of a rotation vector (Rodrigues), for jitter."""
    matrix, _ = _rodrigues(np.asarray(rotvec, dtype=np.float64))
    return matrix


def _rodrigues(rotvec: Array) -> tuple[Array, float]:
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3), 0.0
    k = rotvec / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx, angle
