"""A LeRobot-format dataset (v3.0 or v2.1 layout, docs/design.md, "LeRobot datasets") as a
``Dataset[FlowSample]``, for training the cue adapter on a LeRobot policy.

Read with pyarrow (the ``lerobot`` extra) and OpenCV (video frames):

- v3.0: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/*/*.parquet`` (episode
  ranges and, per camera, the video file and ``from_timestamp``), ``data/*/*.parquet`` (many
  episodes per file), ``videos/<key>/chunk-XXX/file-XXX.mp4``.
- v2.1: ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet and one mp4 per episode
  (``video_path`` of info.json; each video starts at t = 0).

A camera frame is the video frame at ``from_timestamp + timestamp`` (frame number rounded at
the file's fps); ``image``-dtype features are PNG bytes in the parquet. Video frames are
decoded with PyAV where it is installed (LeRobot depends on it, and its wheels decode AV1,
LeRobot's default codec), else with OpenCV, whose wheels before 4.13 (the ones LeRobot 0.4.4
allows) decode no AV1: such a file then raises with the fix (install PyAV, or re-encode to
H.264). Frames are decoded on access, one seek per camera - slow for long random-access
training runs; a decoded cache is the obvious next step.

What LeRobot datasets do not carry, the cue: one (rows, cols) heatmap per episode, grounded
once from the episode's first frame as the runtime grounds, stored beside the dataset as
``meta/cueflow_cues.npy`` (E, rows, cols) float32 (or given by path). No deployment prompt
either, unless the episodes table has a ``deploy_instruction`` column (``cueflow
export-lerobot`` writes one); otherwise adapter training falls back to ``--generic-prompt``.

A sample: the frame's camera images (cameras, 3, h, w) uint8 (cameras in ``info.json``
order, or ``camera_keys``; resized to ``image_size`` when given), ``observation.state``, the
next ``horizon`` actions (the last repeated past the episode's end), the task string, the
episode's cue and index, and the deployment prompt where the episodes table has a
``deploy_instruction`` column.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from torch.utils.data import Dataset

from cueflow_rt.policy.data import FlowSample
from cueflow_rt.policy.errors import CameraKeyError

CUES_FILE = "meta/cueflow_cues.npy"


def _pyarrow() -> Any:
    try:
        return importlib.import_module("pyarrow.parquet")
    except ImportError as e:
        raise ImportError("reading LeRobot parquet files needs pyarrow (the lerobot extra)") from e


def _read_parquet(paths: list[Path]) -> dict[str, list[Any]]:
    """Column name -> Python values of all rows, files concatenated in the given order."""
    pq = _pyarrow()
    out: dict[str, list[Any]] = {}
    for path in paths:
        table = pq.read_table(str(path))
        for name in table.column_names:
            out.setdefault(name, []).extend(table.column(name).to_pylist())
    return out


def camera_features(info: dict[str, Any]) -> list[str]:
    """The camera features (``video`` or ``image`` dtype) of an ``info.json``, in its order."""
    features: dict[str, Any] = info["features"]
    return [k for k, f in features.items() if f.get("dtype") in ("video", "image")]


def read_info(root: str | Path) -> dict[str, Any]:
    info: dict[str, Any] = json.loads((Path(root) / "meta" / "info.json").read_text())
    return info


class LeRobotFormatDataset(Dataset[FlowSample]):
    def __init__(
        self,
        root: str | Path,
        *,
        horizon: int,
        cues: str | Path | None = None,
        camera_keys: list[str] | None = None,
        image_size: int | None = None,
    ) -> None:
        self.root = Path(root)
        self.info = read_info(self.root)
        self.version = str(self.info.get("codebase_version", ""))
        if not self.version.startswith(("v3", "v2")):
            raise ValueError(f"{self.root}: codebase_version {self.version!r}, expected v2.x/v3.x")
        self.fps = float(self.info["fps"])
        self.horizon = horizon
        self.image_size = image_size
        features: dict[str, Any] = self.info["features"]
        visual = camera_features(self.info)
        self.camera_keys = camera_keys or visual
        unknown = [k for k in self.camera_keys if k not in visual]
        if unknown or not self.camera_keys:
            raise CameraKeyError(f"camera keys {unknown or '[]'} not among {visual}")
        self._v3 = self.version.startswith("v3")
        self._episodes = self._read_episodes()
        self._tasks = self._read_tasks()
        columns = self._read_data()
        self._state = np.asarray(columns["observation.state"], dtype=np.float32)
        self._action = np.asarray(columns["action"], dtype=np.float32)
        self._episode = np.asarray(columns["episode_index"], dtype=np.int64).reshape(-1)
        self._timestamp = np.asarray(columns["timestamp"], dtype=np.float64).reshape(-1)
        self._task = np.asarray(columns["task_index"], dtype=np.int64).reshape(-1)
        self._images = {k: columns[k] for k in self.camera_keys if features[k]["dtype"] == "image"}
        order = np.argsort(np.asarray(columns["index"], dtype=np.int64).reshape(-1), kind="stable")
        for name in ("_state", "_action", "_episode", "_timestamp", "_task"):
            setattr(self, name, getattr(self, name)[order])
        self._images = {k: [v[i] for i in order] for k, v in self._images.items()}
        # Last row of each sample's episode (action chunks never cross episodes).
        n = len(self._episode)
        last = np.empty(n, dtype=np.int64)
        for e in np.unique(self._episode):
            rows = np.flatnonzero(self._episode == e)
            last[rows] = rows[-1]
        self._last = last
        cue_path = Path(cues) if cues else self.root / CUES_FILE
        if not cue_path.exists():
            raise FileNotFoundError(
                f"{cue_path}: a LeRobot dataset carries no cue; write one (rows, cols) heatmap per "
                "episode, grounded from its first frame, as an (episodes, rows, cols) .npy"
            )
        self._cues = np.load(cue_path).astype(np.float32)
        episodes = int(self._episode.max()) + 1 if n else 0
        if self._cues.ndim != 3 or self._cues.shape[0] < episodes:
            raise ValueError(f"{cue_path}: shape {self._cues.shape}, need ({episodes}, rows, cols)")

    # ---- metadata --------------------------------------------------------------------------

    def _read_episodes(self) -> dict[int, dict[str, Any]]:
        if self._v3:
            files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
            cols = _read_parquet(files)
            rows = [
                dict(zip(cols, values, strict=True)) for values in zip(*cols.values(), strict=True)
            ]
        else:
            lines = (self.root / "meta" / "episodes.jsonl").read_text().splitlines()
            rows = [json.loads(line) for line in lines if line.strip()]
        return {int(r["episode_index"]): r for r in rows}

    def _read_tasks(self) -> dict[int, str]:
        if not self._v3:
            lines = (self.root / "meta" / "tasks.jsonl").read_text().splitlines()
            entries = [json.loads(line) for line in lines if line.strip()]
            return {int(t["task_index"]): str(t["task"]) for t in entries}
        cols = _read_parquet([self.root / "meta" / "tasks.parquet"])
        # pandas writes the index (the task string, named "task") as a column of that name.
        names = cols.get("task") or cols.get("__index_level_0__")
        if names is None:
            raise ValueError("meta/tasks.parquet has no task strings (index 'task')")
        return {int(i): str(t) for i, t in zip(cols["task_index"], names, strict=True)}

    def _read_data(self) -> dict[str, list[Any]]:
        if self._v3:
            files = sorted((self.root / "data").glob("*/*.parquet"))
        else:
            template = str(self.info["data_path"])
            size = int(self.info.get("chunks_size", 1000))
            files = [
                self.root / template.format(episode_chunk=e // size, episode_index=e)
                for e in sorted(self._episodes)
            ]
        if not files:
            raise FileNotFoundError(f"{self.root}: no data parquet files")
        return _read_parquet(files)

    # ---- frames ----------------------------------------------------------------------------

    def _video(self, key: str, episode: int) -> tuple[Path, float]:
        """The video file holding ``episode``'s frames of camera ``key`` and its start time."""
        meta = self._episodes[episode]
        template = str(self.info["video_path"])
        if self._v3:
            path = template.format(
                video_key=key,
                chunk_index=int(meta[f"videos/{key}/chunk_index"]),
                file_index=int(meta[f"videos/{key}/file_index"]),
            )
            return self.root / path, float(meta[f"videos/{key}/from_timestamp"])
        size = int(self.info.get("chunks_size", 1000))
        path = template.format(episode_chunk=episode // size, video_key=key, episode_index=episode)
        return self.root / path, 0.0

    def _frame(self, key: str, row: int) -> npt.NDArray[np.uint8]:
        import cv2  # only video-backed datasets need OpenCV; policy/ does not otherwise

        if key in self._images:
            cell = self._images[key][row]
            data = cell["bytes"] if isinstance(cell, dict) else cell
            bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        else:
            path, start = self._video(key, int(self._episode[row]))
            bgr = _video_frame(path, start + float(self._timestamp[row]), self.fps)
        if bgr is None:
            raise RuntimeError(f"camera {key}: frame {row} does not decode")
        image = np.asarray(bgr, dtype=np.uint8)
        if self.image_size is not None:
            size = (self.image_size, self.image_size)
            image = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA), np.uint8)
        rgb: npt.NDArray[np.uint8] = image[:, :, ::-1].transpose(2, 0, 1).copy()
        return rgb

    # ---- Dataset ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._episode)

    def __getitem__(self, i: int) -> FlowSample:
        if not 0 <= i < len(self):
            raise IndexError(i)
        rows = np.minimum(np.arange(i, i + self.horizon), self._last[i])
        episode = int(self._episode[i])
        sample = FlowSample(
            images=np.stack([self._frame(k, i) for k in self.camera_keys]),
            state=self._state[i].copy(),
            instruction=self._tasks[int(self._task[i])],
            actions=self._action[rows],
            cue=self._cues[episode].copy(),
            episode=episode,
        )
        deploy = self._episodes.get(episode, {}).get("deploy_instruction")
        if deploy is not None:  # an episode column ``cueflow export-lerobot`` writes
            sample["deploy_instruction"] = str(deploy)
        return sample

    def stats(self) -> dict[str, Any]:
        """``meta/stats.json`` ({} when absent)."""
        path = self.root / "meta" / "stats.json"
        stats: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
        return stats


def _video_frame(path: Path, seconds: float, fps: float) -> npt.NDArray[np.uint8]:
    """The BGR frame of ``path`` at ``seconds`` (its frame number rounded at the file's fps):
    PyAV when installed, else OpenCV."""
    try:
        av = importlib.import_module("av")
    except ImportError:
        return _video_frame_opencv(path, seconds, fps)
    return _video_frame_pyav(av, path, seconds, fps)


def _video_frame_pyav(av: Any, path: Path, seconds: float, fps: float) -> npt.NDArray[np.uint8]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        rate = float(stream.average_rate or fps)
        index = round(seconds * rate)
        # Seek to the key frame at or before the frame, then decode up to it; half a frame of
        # slack absorbs the rounding of presentation times.
        target = index / rate - 0.5 / rate
        container.seek(max(0, int(target / stream.time_base)), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.pts is not None and float(frame.pts * stream.time_base) >= target:
                rgb: npt.NDArray[np.uint8] = frame.to_ndarray(format="rgb24")
                return np.ascontiguousarray(rgb[:, :, ::-1])
    raise RuntimeError(f"{path}: PyAV decoded no frame {index}")


def _video_frame_opencv(path: Path, seconds: float, fps: float) -> npt.NDArray[np.uint8]:
    import cv2

    capture = cv2.VideoCapture(str(path))
    try:
        index = round(seconds * (capture.get(cv2.CAP_PROP_FPS) or fps))
        capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, bgr = capture.read()
    finally:
        capture.release()
    if not ok:
        raise RuntimeError(
            f"{path}: OpenCV decoded no frame {index} (if the file is AV1, LeRobot's default, "
            "install PyAV (pip install av), or re-encode it: ffmpeg -i in.mp4 -c:v libx264 "
            "-pix_fmt yuv420p out.mp4)"
        )
    return np.asarray(bgr, dtype=np.uint8)


def load_lerobot_dataset(
    root: str, horizon: str = "50", cues: str = "", image_size: str = ""
) -> LeRobotFormatDataset:
    """The ``--dataset cueflow_rt.policy.lerobot_dataset:load_lerobot_dataset`` factory
    (string arguments, as ``--dataset-arg key=value`` passes them)."""
    return LeRobotFormatDataset(
        root,
        horizon=int(horizon),
        cues=cues or None,
        image_size=int(image_size) if image_size else None,
    )
