"""Frames to a video file for people to look at (OpenCV's writer, MP4 by default)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt


def write_video(
    path: str | Path,
    frames: Iterable[npt.NDArray[np.uint8]],
    fps: float = 15.0,
    codec: str = "mp4v",
) -> int:
    """Writes RGB frames (all one size); returns how many were written."""
    writer: cv2.VideoWriter | None = None
    count = 0
    try:
        for rgb in frames:
            if writer is None:
                h, w = rgb.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*codec), fps, (w, h))
                if not writer.isOpened():
                    raise OSError(f"cannot open a {codec} video writer for {path}")
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    return count
