"""Camera profiles: the device stream, the stereo crop, intrinsics and the mount."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt

from cueflow_rt.config._reader import FloatTuple, Vec3, open_profile


@dataclass(frozen=True)
class StereoCrop:
    """Which part of a side-by-side stereo frame is the image the runtime uses."""

    eye: Literal["left", "right"]
    x: int
    y: int
    width: int
    height: int


@dataclass(frozen=True)
class CameraMount:
    """Pose of the camera's optical frame (OpenCV: x right, y down, z forward) in ``parent``."""

    parent: str  # a frame of the arm's URDF (base_link for a fixed camera, link6 for a wrist one)
    xyz: Vec3
    rpy: Vec3
    nominal: bool  # true: a design value, calibrate before trusting it for 3D


@dataclass(frozen=True)
class CameraProfile:
    """A camera as the runtime sees it: the image after any stereo crop, and its intrinsics."""

    name: str
    model: str
    role: Literal["third_person", "wrist"]
    source: Path
    device: str
    pixel_format: str
    frame_width: int  # what the device delivers (both eyes for a side-by-side stereo camera)
    frame_height: int
    rate_hz: float
    stereo: StereoCrop | None
    width: int  # the image the runtime uses (one eye)
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: FloatTuple  # k1, k2, p1, p2, k3 (OpenCV order)
    depth_enabled: bool
    mount: CameraMount

    @property
    def camera_matrix(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def crop(self, frame: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """The used image out of a device frame (the chosen eye of a side-by-side frame)."""
        if frame.shape[0] != self.frame_height or frame.shape[1] != self.frame_width:
            raise ValueError(
                f"camera {self.name}: frame is {frame.shape[1]}x{frame.shape[0]}, "
                f"expected {self.frame_width}x{self.frame_height}"
            )
        if self.stereo is None:
            return frame
        s = self.stereo
        return frame[s.y : s.y + s.height, s.x : s.x + s.width]


def load_camera_profile(name_or_path: str | os.PathLike[str]) -> CameraProfile:
    """Load ``hw_profiles/cameras/<name>.toml`` (or a path) into a :class:`CameraProfile`."""
    root, path = open_profile("camera", name_or_path)
    stream = root.table("stream")
    frame_w, frame_h = stream.integer("frame_width", 1), stream.integer("frame_height", 1)
    device, pixel_format = stream.string("device"), stream.string("pixel_format")
    rate_hz = stream.number("rate_hz", positive=True)
    stream.done()

    stereo: StereoCrop | None = None
    if root.has("stereo"):
        st = root.table("stereo")
        st.choice("layout", ("side_by_side",))
        eye = cast(Literal["left", "right"], st.choice("eye", ("left", "right")))
        x, y, w, h = st.integers("crop", 4, lo=0)
        if x + w > frame_w or y + h > frame_h or w == 0 or h == 0:
            raise st.error(
                "crop", f"[{x}, {y}, {w}, {h}] does not fit the {frame_w}x{frame_h} frame"
            )
        half = frame_w // 2
        if (eye == "left" and x + w > half) or (eye == "right" and x < half):
            raise st.error("crop", f"does not lie in the {eye} half of the side-by-side frame")
        stereo = StereoCrop(eye, x, y, w, h)
        st.done()
    image_w, image_h = (stereo.width, stereo.height) if stereo else (frame_w, frame_h)

    intr = root.table("intrinsics")
    width, height = intr.integer("width", 1), intr.integer("height", 1)
    if (width, height) != (image_w, image_h):
        raise intr.error(
            "width", f"intrinsics are for {width}x{height}, the image is {image_w}x{image_h}"
        )
    fx, fy = intr.number("fx", positive=True), intr.number("fy", positive=True)
    cx, cy = intr.number("cx", 0.0, float(width)), intr.number("cy", 0.0, float(height))
    distortion = intr.numbers("distortion", 5)
    intr.done()

    mount_t = root.table("mount")
    mount = CameraMount(
        mount_t.string("parent"), mount_t.vec3("xyz"), mount_t.vec3("rpy"), mount_t.flag("nominal")
    )
    mount_t.done()

    depth_enabled = root.flag("depth_enabled")
    out = CameraProfile(
        name=root.string("name"),
        model=root.string("model"),
        role=cast(Literal["third_person", "wrist"], root.choice("role", ("third_person", "wrist"))),
        source=path,
        device=device,
        pixel_format=pixel_format,
        frame_width=frame_w,
        frame_height=frame_h,
        rate_hz=rate_hz,
        stereo=stereo,
        width=width,
        height=height,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        distortion=distortion,
        depth_enabled=depth_enabled,
        mount=mount,
    )
    root.done()
    return out
