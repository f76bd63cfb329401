"""Pinhole cameras: intrinsics (from a hardware camera profile) and projection.

Pixel convention: pixel (i, j) has its centre at (x=j, y=i), as in OpenCV. Scaling a camera to a
smaller image therefore maps ``cx -> (cx + 0.5) * s - 0.5``, the same mapping ``cv2.resize`` applies,
so a frame rendered at policy resolution lines up with a resized full-resolution frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cueflow_rt.sim.geometry import Array, Pose


class CameraProfileLike(Protocol):
    """What we read from ``cueflow_rt.config.CameraProfile`` (kept structural so the sim does not
    depend on the profile's other fields)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def from_profile(profile: CameraProfileLike) -> Intrinsics:
        return Intrinsics(
            int(profile.width),
            int(profile.height),
            float(profile.fx),
            float(profile.fy),
            float(profile.cx),
            float(profile.cy),
        )

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )

    def cropped(self, x: int, y: int, width: int, height: int) -> Intrinsics:
        """The camera of the ``width`` x ``height`` window at (x, y) of this image: source pixel
        (x, y) becomes pixel (0, 0), so the window renders as the cut of the full frame."""
        return Intrinsics(width, height, self.fx, self.fy, self.cx - x, self.cy - y)

    def matrix(self) -> Array:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


NEAR_PLANE_M = 0.02


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics plus the camera-to-world pose (OpenCV axes: x right, y down, z forward)."""

    intrinsics: Intrinsics
    pose: Pose

    def to_camera(self, points_world: Array) -> Array:
        """(n, 3) world points -> (n, 3) camera-frame points."""
        return (np.asarray(points_world) - self.pose.position) @ self.pose.rotation

    def project_camera(self, points_cam: Array) -> Array:
        """(n, 3) camera-frame points (z > 0) -> (n, 2) pixel coordinates."""
        k = self.intrinsics
        z = points_cam[:, 2]
        return np.stack(
            [k.fx * points_cam[:, 0] / z + k.cx, k.fy * points_cam[:, 1] / z + k.cy], axis=1
        )

    def project(self, points_world: Array) -> tuple[Array, Array]:
        """Pixels and depths of world points; depth <= NEAR_PLANE_M means not drawable."""
        cam = self.to_camera(points_world)
        depth = cam[:, 2]
        safe = cam.copy()
        safe[:, 2] = np.maximum(depth, NEAR_PLANE_M)
        return self.project_camera(safe), depth

    def with_resolution(self, width: int, height: int) -> Camera:
        return Camera(self.intrinsics.scaled_to(width, height), self.pose)

    def cropped(self, x: int, y: int, width: int, height: int) -> Camera:
        return Camera(self.intrinsics.cropped(x, y, width, height), self.pose)
