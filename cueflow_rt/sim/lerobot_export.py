"""``cueflow export-lerobot SRC DST``: a demonstration corpus (``sim/dataset.py``'s layout) written
again as a LeRobot v3.0 dataset, the layout ``LeRobotDataset(repo_id, root=DST)`` reads.

Why an export and not a second writer in ``gen-data``: training reads the corpus through one
decompressed memmap of all frames (``DemoDataset``), which parquet with PNG cells cannot match,
and the corpus needs only numpy to write. The export needs pyarrow (the ``lerobot`` extra) and
OpenCV (PNG encoding); its cameras are ``image`` features, PNG bytes in the data parquet, so no
video encoder is involved.

What is written (the v3.0 layout of ``docs/datasets.md``):

- ``data/chunk-000/file-000.parquet`` (rolling to a new file past ``data_files_size_in_mb``):
  one row per frame in ``index`` order, one row group per episode, with one image column per
  camera (``observation.images.third_person``, ``observation.images.wrist``: {bytes, path}
  structs), ``observation.state`` and ``action`` (fixed-size float32 lists), the five default
  columns (``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``) and
  ``cueflow.cue``, the episode's cue flattened row-major (rows x cols, given as ``cue_grid``
  in info.json), declared as a float32 feature. Not ``observation.*``: LeRobot makes every
  ``observation.*`` feature a policy input (STATE), so a policy ``lerobot-train`` trains on the
  export would list the cue among the inputs its robot must supply.
- ``meta/episodes/chunk-000/file-000.parquet``: per episode its tasks, length, data file and
  global frame range, plus ``deploy_instruction`` (the prompt without the target descriptor,
  for adapter training's generic-prompt switch; LeRobot keeps extra episode columns).
- ``meta/tasks.parquet``: the task strings as a pandas index named ``task`` beside
  ``task_index`` (the pandas metadata is written by hand: pandas is not a dependency).
- ``meta/stats.json``: the corpus's state and action statistics, per-channel image statistics
  in [0, 1] with shape (3, 1, 1), and the cue's.
- ``meta/info.json``: ``codebase_version`` "v3.0", an integer ``fps``, the features and totals.
- ``meta/cueflow_cues.npy`` (episodes, rows, cols) and ``meta/cueflow_target_masks.npz`` (each
  episode's first-frame ground-truth mask, bit-packed, and its shape): what LeRobot has no
  feature for at full resolution, for ``policy/lerobot_dataset.py`` and the cue-format ablation.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.sim.dataset import load_episode, read_episodes, read_info

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_SIZE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CUES_FILE = "meta/cueflow_cues.npy"
MASKS_FILE = "meta/cueflow_target_masks.npz"
# The cue column: outside observation.*, which LeRobot would make a policy input.
CUE_FEATURE = "cueflow.cue"
IMAGE_STATS_MAX_FRAMES = 10_000  # LeRobot samples at most this many frames for image stats
QUANTILES = (1, 10, 50, 90, 99)
DEFAULT_COLUMNS = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


class ExportError(CueflowError, ValueError):
    """A corpus that cannot be written as a LeRobot dataset as it is (say, a fractional fps)."""


def _arrow() -> tuple[Any, Any]:
    try:
        return importlib.import_module("pyarrow"), importlib.import_module("pyarrow.parquet")
    except ImportError as e:
        raise ImportError("writing LeRobot parquet files needs pyarrow (the lerobot extra)") from e


def integer_fps(fps: object) -> int:
    """LeRobot's ``fps`` is an integer: a corpus recorded at a fractional rate is refused."""
    value = float(str(fps))
    if not value.is_integer() or value <= 0:
        raise ExportError(f"fps {fps!r}: a LeRobot dataset needs a positive integer frame rate")
    return int(value)


def camera_keys(info: dict[str, Any]) -> list[str]:
    return [f"observation.images.{name}" for name in info["cameras"]]


def png(image_chw: npt.NDArray[np.uint8]) -> bytes:
    import cv2

    ok, encoded = cv2.imencode(
        ".png", np.ascontiguousarray(image_chw.transpose(1, 2, 0)[..., ::-1])
    )
    if not ok:
        raise ExportError("a frame did not encode as PNG")
    return bytes(encoded.tobytes())


def _stats(
    values: npt.NDArray[np.floating[Any]], axis: int | tuple[int, ...] = 0
) -> dict[str, Any]:
    v = values.astype(np.float64)
    out: dict[str, Any] = {
        "min": v.min(axis),
        "max": v.max(axis),
        "mean": v.mean(axis),
        "std": v.std(axis),
    }
    for q in QUANTILES:
        out[f"q{q:02d}"] = np.percentile(v, q, axis=axis)
    return out


def image_stats(frames: npt.NDArray[np.uint8]) -> dict[str, Any]:
    """Per-channel statistics of (N, 3, S, S) uint8 frames in [0, 1], each of shape (3, 1, 1)."""
    stats = _stats(frames.astype(np.float32) / 255.0, axis=(0, 2, 3))
    out: dict[str, Any] = {k: v.reshape(3, 1, 1).tolist() for k, v in stats.items()}
    out["count"] = [int(frames.shape[0])]
    return out


def vector_stats(values: npt.NDArray[np.floating[Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {k: v.tolist() for k, v in _stats(values).items()}
    out["count"] = [int(values.shape[0])]
    return out


class _DataFiles:
    """The data parquet files: one row group per episode, a new file past the size limit."""

    def __init__(self, root: Path, schema: Any, limit_bytes: int) -> None:
        self.root, self.schema, self.limit = root, schema, limit_bytes
        self.file_index, self.bytes, self.writer = 0, 0, None

    def write(self, table: Any) -> int:
        _, pq = _arrow()
        if self.writer is not None and self.bytes + table.nbytes > self.limit:
            self.close()
            self.file_index += 1
            self.bytes = 0
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=0, file_index=self.file_index)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(str(path), self.schema, compression="snappy")
        self.writer.write_table(table, row_group_size=max(1, table.num_rows))
        self.bytes += table.nbytes
        return self.file_index

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def data_schema(cameras: list[str], cue_size: int) -> Any:
    pa, _ = _arrow()
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    vector = pa.list_(pa.float32(), 7)
    fields = [(key, image) for key in cameras]
    fields += [("observation.state", vector), ("action", vector)]
    fields += [(CUE_FEATURE, pa.list_(pa.float32(), cue_size))]
    fields += [
        (name, pa.float32() if t == "float32" else pa.int64())
        for name, t in DEFAULT_COLUMNS.items()
    ]
    return pa.schema(fields)


def episode_table(
    episode: dict[str, npt.NDArray[Any]], index: int, cameras: list[str], schema: Any
) -> Any:
    pa, _ = _arrow()
    n = len(episode["action"])
    images = episode["observation.images"]
    columns: dict[str, Any] = {
        key: [{"bytes": png(images[t, c]), "path": None} for t in range(n)]
        for c, key in enumerate(cameras)
    }
    columns["observation.state"] = episode["observation.state"].astype(np.float32).tolist()
    columns["action"] = episode["action"].astype(np.float32).tolist()
    cue = episode["cue"].astype(np.float32).reshape(-1).tolist()
    columns[CUE_FEATURE] = [cue] * n
    columns["timestamp"] = episode["timestamp"].astype(np.float32)
    columns["frame_index"] = episode["frame_index"].astype(np.int64)
    columns["episode_index"] = np.full(n, index, dtype=np.int64)
    columns["index"] = episode["index"].astype(np.int64)
    columns["task_index"] = episode["task_index"].astype(np.int64)
    return pa.table({name: columns[name] for name in schema.names}, schema=schema)


def tasks_table(tasks: list[str]) -> Any:
    """``tasks.parquet`` as pandas writes a frame indexed by ``task``: the index stored as a
    column and named in the ``pandas`` schema metadata, so ``pd.read_parquet`` restores it."""
    pa, _ = _arrow()
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "task": pa.array(tasks, pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [_pandas_column(None, "unicode", "object", {"encoding": "UTF-8"})],
        "columns": [
            _pandas_column("task_index", "int64", "int64"),
            _pandas_column("task", "unicode", "object"),
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _pandas_column(
    name: str | None, pandas_type: str, numpy_type: str, metadata: dict[str, str] | None = None
) -> dict[str, Any]:
    return {
        "name": name,
        "field_name": name,
        "pandas_type": pandas_type,
        "numpy_type": numpy_type,
        "metadata": metadata,
    }


def features(info: dict[str, Any], cameras: list[str], cue_size: int) -> dict[str, Any]:
    size = int(info["image_size"])
    source = info["features"]
    image = {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    out: dict[str, Any] = {key: dict(image) for key in cameras}
    out["observation.state"] = {
        "dtype": "float32",
        "shape": [7],
        "names": source["observation.state"]["names"],
    }
    out["action"] = {"dtype": "float32", "shape": [7], "names": source["action"]["names"]}
    out[CUE_FEATURE] = {"dtype": "float32", "shape": [cue_size], "names": None}
    out.update({k: {"dtype": t, "shape": [1], "names": None} for k, t in DEFAULT_COLUMNS.items()})
    return out


def export_lerobot(source: str | Path, destination: str | Path) -> Path:
    """Write the corpus at ``source`` as a LeRobot v3.0 dataset at ``destination`` (which must
    not hold a dataset yet); returns ``destination``."""
    _, pq = _arrow()
    src, dst = Path(source), Path(destination)
    if (dst / "meta" / "info.json").exists():
        raise FileExistsError(f"{dst} already holds a dataset")
    info, episodes = read_info(src), read_episodes(src)
    fps = integer_fps(info["fps"])
    cameras = camera_keys(info)
    first = load_episode(src, 0)
    cue_shape = tuple(int(n) for n in first["cue"].shape)
    cue_size = int(np.prod(cue_shape))
    schema = data_schema(cameras, cue_size)
    files = _DataFiles(dst, schema, DATA_FILE_SIZE_MB * 1024 * 1024)
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    cues, masks, frames_for_stats = [], {}, []
    start = 0
    stride = max(1, int(info["total_frames"]) // IMAGE_STATS_MAX_FRAMES)
    try:
        for e, meta in enumerate(episodes):
            episode = first if e == 0 else load_episode(src, e)
            n = len(episode["action"])
            task = str(meta["tasks"][0])
            tasks.setdefault(task, len(tasks))
            episode["task_index"] = np.full(n, tasks[task], dtype=np.int64)
            file_index = files.write(episode_table(episode, e, cameras, schema))
            rows.append(_episode_row(e, meta, n, start, file_index))
            cues.append(episode["cue"].astype(np.float32))
            masks[f"{e}_packed"] = np.packbits(episode["target_mask"])
            masks[f"{e}_shape"] = np.asarray(episode["target_mask"].shape, dtype=np.int64)
            global_rows = np.arange(start, start + n)
            frames_for_stats.append(episode["observation.images"][global_rows % stride == 0])
            start += n
    finally:
        files.close()
    _write_episodes(dst, rows)
    pq.write_table(tasks_table(list(tasks)), str(dst / "meta" / "tasks.parquet"))
    np.save(dst / CUES_FILE, np.stack(cues))
    np.savez_compressed(dst / MASKS_FILE, **masks)  # type: ignore[arg-type]
    _write_stats(src, dst, cameras, np.concatenate(frames_for_stats), np.stack(cues))
    out_info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": info.get("robot_type"),
        "fps": fps,
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_MB,
        "video_files_size_in_mb": 200,
        "data_path": DATA_PATH,
        "video_path": None,
        "splits": {"train": f"0:{len(episodes)}"},
        "features": features(info, cameras, cue_size),
        "cue_grid": list(cue_shape),
        "corpus": info.get("corpus"),
    }
    (dst / "meta" / "info.json").write_text(json.dumps(out_info, indent=1) + "\n")
    return dst


def _episode_row(
    e: int, meta: dict[str, Any], n: int, start: int, file_index: int
) -> dict[str, Any]:
    return {
        "episode_index": e,
        "tasks": [str(t) for t in meta["tasks"]],
        "length": n,
        "data/chunk_index": 0,
        "data/file_index": file_index,
        "dataset_from_index": start,
        "dataset_to_index": start + n,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
        "deploy_instruction": str(meta["deploy_instruction"]),
    }


def _write_episodes(dst: Path, rows: list[dict[str, Any]]) -> None:
    pa, pq = _arrow()
    types = {"tasks": pa.list_(pa.string()), "deploy_instruction": pa.string()}
    table = pa.table({k: pa.array([r[k] for r in rows], types.get(k, pa.int64())) for k in rows[0]})
    path = dst / EPISODES_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def _write_stats(
    src: Path,
    dst: Path,
    cameras: list[str],
    frames: npt.NDArray[np.uint8],
    cues: npt.NDArray[np.float32],
) -> None:
    stats: dict[str, Any] = json.loads((src / "meta" / "stats.json").read_text())
    for c, key in enumerate(cameras):
        stats[key] = image_stats(frames[:, c])
    stats[CUE_FEATURE] = vector_stats(cues.reshape(len(cues), -1))
    (dst / "meta" / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")


def export_lerobot_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow export-lerobot", description=__doc__)
    parser.add_argument("source", type=Path, help="a corpus written by cueflow gen-data")
    parser.add_argument("destination", type=Path, help="the LeRobot v3.0 dataset to write")
    args = parser.parse_args(argv)
    out = export_lerobot(args.source, args.destination)
    print(f"LeRobot v3.0 dataset: {out}")
    return 0
