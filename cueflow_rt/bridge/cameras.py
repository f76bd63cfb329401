"""The bridge's cameras: real ones through OpenCV, and the policy's views built from them.

A :class:`CameraSource` delivers the image the runtime uses, RGB, after the profile's stereo crop
(the ZED 2 over UVC sends both eyes side by side; its profile keeps the left one).
:class:`RealCameras` stacks the third-person and the wrist camera into the policy's views,
letterboxed to the server's image size the way the policy was trained (openpi's resize with pad:
:func:`letterbox`, kept equal to ``grounding.transform.PolicyImageTransform`` by a test; the
robot side does not import System 2), and hands out the third-person camera's full frame for
grounding. A server whose policy was trained on other views says so (its ``views`` extra, read
into :class:`PolicyViews`): the third-person image cut to a fixed region of the frame, the wrist
image cropped to the square; :func:`policy_view` cuts them the same way. The simulated cameras of the embedded default live in
:mod:`cueflow_rt.demo.sim_cameras`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.bridge.errors import CameraError
from cueflow_rt.config import CameraProfile

__all__ = [
    "CameraRig",
    "CameraSource",
    "Capture",
    "OpenCVCamera",
    "PolicyViews",
    "RealCameras",
    "letterbox",
    "policy_view",
]

RgbFrame = npt.NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class Capture:
    views: RgbFrame  # (cameras, S, S, 3): third-person, wrist
    first_frame: RgbFrame | None  # (H, W, 3) the third-person camera's full image, when asked


class CameraRig(Protocol):
    """What the observation loop captures from, once per action step."""

    def capture(self, now: float, *, full_frame: bool) -> Capture: ...

    def close(self) -> None: ...


class CameraSource(Protocol):
    name: str

    def read(self) -> RgbFrame: ...

    def close(self) -> None: ...


class _Capture(Protocol):  # the part of cv2.VideoCapture used here
    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's name

    def read(self) -> tuple[bool, Any]: ...

    def set(self, prop: int, value: float) -> bool: ...

    def release(self) -> None: ...


class OpenCVCamera:
    """One V4L2/UVC device as the profile describes it: the device frame size and rate are
    requested, every frame is checked against the profile's size, then cropped to the used eye
    and converted from OpenCV's BGR to RGB."""

    def __init__(
        self,
        profile: CameraProfile,
        device: str | int | None = None,
        *,
        open_capture: Callable[[str | int], _Capture] | None = None,
    ) -> None:
        self.profile = profile
        self.name = profile.name
        source: str | int = profile.device if device is None else device
        if isinstance(source, str) and source.isdigit():
            source = int(source)
        opener = open_capture or _open_cv2
        self._capture = opener(source)
        if not self._capture.isOpened():
            raise CameraError(
                f"camera {profile.name}: cannot open {source!r} (check the device node, "
                "permissions and that no other process holds it)"
            )
        self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, profile.frame_width)
        self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, profile.frame_height)
        self._capture.set(cv2.CAP_PROP_FPS, profile.rate_hz)

    def read(self) -> RgbFrame:
        ok, frame = self._capture.read()
        if not ok or frame is None:
            raise CameraError(f"camera {self.name}: no frame (device unplugged or stalled)")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise CameraError(f"camera {self.name}: expected BGR uint8 frames, got "
                              f"{frame.shape} {frame.dtype}")  # fmt: skip
        try:
            used = self.profile.crop(frame)
        except ValueError as error:
            raise CameraError(str(error)) from error
        rgb: RgbFrame = np.ascontiguousarray(used[:, :, ::-1])
        return rgb

    def close(self) -> None:
        self._capture.release()


def _open_cv2(source: str | int) -> _Capture:
    capture: _Capture = cv2.VideoCapture(source)
    return capture


def letterbox(image: RgbFrame, size: int) -> RgbFrame:
    """Fit inside ``size`` x ``size`` keeping the aspect ratio, zero padding centred (INTER_AREA)."""
    h, w = image.shape[:2]
    s = min(size / w, size / h)
    rw, rh = round(w * s), round(h * s)
    resized = np.asarray(cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA))
    out = np.zeros((size, size, *image.shape[2:]), dtype=image.dtype)
    ox, oy = (size - rw) // 2, (size - rh) // 2
    out[oy : oy + rh, ox : ox + rw] = resized
    return out


@dataclass(frozen=True)
class PolicyViews:
    """How the server's policy cuts its images from the cameras (``BaseConfig``'s view
    options): ``third_person_roi`` (x, y, width, height in the third-person frame's pixels, or
    None for the whole frame letterboxed), ``wrist_fit`` ("letterbox" or "crop"), and
    ``cue_patch``, the policy-image pixels per cue cell (the region's grid)."""

    third_person_roi: tuple[int, int, int, int] | None = None
    wrist_fit: str = "letterbox"
    cue_patch: int = 1

    @staticmethod
    def from_extras(image_size: int, extras: dict[str, Any]) -> PolicyViews:
        """The views an action spec's extras announce (a server that says nothing: letterbox);
        ValueError naming what is malformed."""
        views = extras.get("views") or {}
        roi = views.get("third_person_roi")
        grid = extras.get("cue_grid") or [image_size]
        if roi is not None and (len(roi) != 4 or not all(isinstance(v, int) for v in roi)):
            raise ValueError(f"views.third_person_roi {roi!r}: four integers x, y, width, height")
        fit = views.get("wrist_fit", "letterbox")
        if fit not in ("letterbox", "crop"):
            raise ValueError(f"views.wrist_fit {fit!r}: letterbox or crop")
        cells = int(grid[0])
        if cells < 1 or image_size % cells:
            raise ValueError(f"cue_grid {grid} does not tile a {image_size} px image")
        return PolicyViews(None if roi is None else tuple(roi), str(fit), image_size // cells)


def policy_view(
    image: RgbFrame,
    size: int,
    roi: tuple[int, int, int, int] | None = None,
    fit: str = "letterbox",
) -> RgbFrame:
    """``image`` as the policy sees it: cut to ``roi`` (no padding: the region is square), or
    letterboxed, or (``fit="crop"``) filled and centre-cropped, as
    ``grounding.transform.PolicyImageTransform`` does (a test keeps them equal)."""
    if roi is not None:
        x, y, w, h = roi
        if x < 0 or y < 0 or x + w > image.shape[1] or y + h > image.shape[0]:
            raise CameraError(f"the policy's region {roi} reaches outside the "
                              f"{image.shape[1]}x{image.shape[0]} frame")  # fmt: skip
        region = np.ascontiguousarray(image[y : y + h, x : x + w])
        return np.asarray(cv2.resize(region, (size, size), interpolation=cv2.INTER_AREA))
    if fit == "letterbox":
        return letterbox(image, size)
    h, w = image.shape[:2]
    s = max(size / w, size / h)
    rw, rh = round(w * s), round(h * s)
    resized = np.asarray(cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA))
    ox, oy = -((size - rw) // 2), -((size - rh) // 2)  # the transform's (floored) centring
    return np.ascontiguousarray(resized[oy : oy + size, ox : ox + size])


class RealCameras:
    """The third-person and the wrist camera as the policy sees them."""

    def __init__(
        self,
        third_person: CameraSource,
        wrist: CameraSource,
        image_size: int,
        views: PolicyViews | None = None,
    ) -> None:
        if image_size < 1:
            raise ValueError("image_size must be positive")
        self.third_person, self.wrist = third_person, wrist
        self.image_size = image_size
        self.views = views or PolicyViews()

    def capture(self, now: float, *, full_frame: bool) -> Capture:
        tp, wr = self.third_person.read(), self.wrist.read()
        size, views = self.image_size, self.views
        views_now = np.stack(
            [
                policy_view(tp, size, views.third_person_roi),
                policy_view(wr, size, fit=views.wrist_fit),
            ]
        )
        return Capture(views_now, tp if full_frame else None)

    def close(self) -> None:
        self.third_person.close()
        self.wrist.close()
