"""Demonstrations on disk, and a torch ``Dataset`` of ``FlowSample`` over them.

Layout (``docs/datasets.md``): LeRobot v3.0's metadata files and column names, with one
compressed numpy archive per episode in place of the shared Parquet/MP4 shards (pyarrow and a
video encoder are not dependencies of this project; numpy can write and read this alone)::

    meta/info.json        codebase_version, fps, features, totals, splits, data_path, ...
    meta/stats.json       {feature: {min, max, mean, std, count, q01, q10, q50, q90, q99}}
    meta/tasks.jsonl      {"task_index", "task"} per line
    meta/episodes.jsonl   {"episode_index", "tasks", "length", "dataset_from_index", ...}
    data/chunk-000/episode_000000.npz
        observation.images   (T, cameras, 3, S, S) uint8
        observation.state    (T, 7) float32
        action               (T, 7) float32
        timestamp, frame_index, index, task_index
        target_mask_packed   the first frame's ground-truth mask, np.packbits, + target_mask_shape
        cue                  (rows, cols) float32, grounded once from the first frame
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, cast, get_args

import numpy as np
import numpy.typing as npt
from torch.utils.data import Dataset

from cueflow_rt.grounding.cue import CueConfig, CueFormat, make_cue
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.data import FlowSample
from cueflow_rt.policy.errors import ViewConfigError
from cueflow_rt.sim.record import CAMERAS, Demonstration

CODEBASE_VERSION = "cueflow-npz-1 (lerobot v3.0 metadata)"
DATA_PATH = "data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.npz"
CHUNKS_SIZE = 1000
QUANTILES = (1, 10, 50, 90, 99)


def _stats(values: npt.NDArray[np.float32]) -> dict[str, list[float]]:
    v = values.astype(np.float64)
    out = {
        "min": v.min(0).tolist(),
        "max": v.max(0).tolist(),
        "mean": v.mean(0).tolist(),
        "std": v.std(0).tolist(),
        "count": [int(v.shape[0])],
    }
    for q in QUANTILES:
        out[f"q{q:02d}"] = np.percentile(v, q, axis=0).tolist()
    return out


class DatasetWriter:
    """Appends episodes; ``close()`` writes the metadata (a dataset without it is incomplete)."""

    def __init__(self, root: Path, *, fps: float, corpus: str, extra: dict[str, Any] | None = None):
        self.root = Path(root)
        if (self.root / "meta" / "info.json").exists():
            raise FileExistsError(f"{self.root} already holds a dataset")
        self.fps = fps
        self.corpus = corpus
        self.extra = dict(extra or {})
        self.episodes: list[dict[str, Any]] = []
        self.tasks: dict[str, int] = {}
        self._frames = 0
        self._states: list[npt.NDArray[np.float32]] = []
        self._actions: list[npt.NDArray[np.float32]] = []
        self._shape: tuple[int, ...] | None = None
        self._cue_shape: tuple[int, ...] | None = None

    def add(self, demo: Demonstration) -> int:
        index = len(self.episodes)
        task = self.tasks.setdefault(demo.instruction, len(self.tasks))
        n = demo.length
        if self._shape is None:
            self._shape, self._cue_shape = demo.images.shape[1:], demo.cue.shape
        elif demo.images.shape[1:] != self._shape or demo.cue.shape != self._cue_shape:
            raise ValueError("every episode of a dataset has the same image and cue shapes")
        path = self.root / DATA_PATH.format(chunk_index=index // CHUNKS_SIZE, episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        frames = np.arange(n, dtype=np.int64)
        arrays: dict[str, npt.NDArray[Any]] = {
            "observation.images": demo.images,
            "observation.state": demo.state,
            "action": demo.action,
            "timestamp": (frames / self.fps).astype(np.float32),
            "frame_index": frames,
            "index": frames + self._frames,
            "task_index": np.full(n, task, dtype=np.int64),
            "target_mask_packed": np.packbits(demo.target_mask),
            "target_mask_shape": np.asarray(demo.target_mask.shape, dtype=np.int64),
            "cue": demo.cue,
        }
        if demo.action_chunk is not None:
            if demo.action_chunk.shape[:1] != (n,) or demo.action_chunk.shape[2:] != (7,):
                raise ValueError(f"action_chunk of shape {demo.action_chunk.shape} for {n} frames")
            arrays["action_chunk"] = demo.action_chunk
        # numpy's stub lets a ** mapping fill allow_pickle (bool); every key here is an array.
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
        self.episodes.append(
            {
                "episode_index": index,
                "tasks": [demo.instruction],
                "length": n,
                "dataset_from_index": self._frames,
                "dataset_to_index": self._frames + n,
                "data/chunk_index": index // CHUNKS_SIZE,
                "instruction": demo.instruction,
                "deploy_instruction": demo.deploy_instruction,
                "paraphrases": list(demo.paraphrases),
                "outcome": demo.outcome.value,
                **{k: v for k, v in demo.meta.items()},
            }
        )
        self._frames += n
        self._states.append(demo.state)
        self._actions.append(demo.action)
        return index

    def close(self) -> None:
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        if not self.episodes or self._shape is None or self._cue_shape is None:
            raise ValueError("no episodes to write")
        with (meta / "episodes.jsonl").open("w") as f:
            for e in self.episodes:
                f.write(json.dumps(e) + "\n")
        with (meta / "tasks.jsonl").open("w") as f:
            for task, i in self.tasks.items():
                f.write(json.dumps({"task_index": i, "task": task}) + "\n")
        stats = {
            "observation.state": _stats(np.concatenate(self._states)),
            "action": _stats(np.concatenate(self._actions)),
        }
        (meta / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")
        cams, _, size, _ = self._shape
        motors = [f"joint{i}" for i in range(1, 7)] + ["gripper_opening_m"]
        info = {
            "codebase_version": CODEBASE_VERSION,
            "corpus": self.corpus,
            "fps": self.fps,
            "robot_type": "agilex_piper",
            "total_episodes": len(self.episodes),
            "total_frames": self._frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_path": DATA_PATH,
            "video_path": None,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "cameras": list(CAMERAS[:cams]),
            "image_size": size,
            "features": {
                "observation.images": {
                    "dtype": "uint8",
                    "shape": list(self._shape),
                    "names": ["camera", "channels", "height", "width"],
                },
                "observation.state": {"dtype": "float32", "shape": [7], "names": motors},
                "action": {"dtype": "float32", "shape": [7], "names": motors},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                "index": {"dtype": "int64", "shape": [1], "names": None},
                "task_index": {"dtype": "int64", "shape": [1], "names": None},
                "cue": {"dtype": "float32", "shape": list(self._cue_shape), "names": None},
                "target_mask": {"dtype": "bool", "shape": "first frame, full resolution"},
            },
            **self.extra,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=1) + "\n")


def read_info(root: Path) -> dict[str, Any]:
    info: dict[str, Any] = json.loads((Path(root) / "meta" / "info.json").read_text())
    return info


def read_episodes(root: Path) -> list[dict[str, Any]]:
    lines = (Path(root) / "meta" / "episodes.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def unpack_mask(packed: npt.NDArray[np.uint8], shape: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """The first frame's mask from ``target_mask_packed`` and ``target_mask_shape``."""
    dims = tuple(int(s) for s in np.asarray(shape))
    return np.unpackbits(packed)[: int(np.prod(dims))].reshape(dims).astype(bool)


def load_episode(root: Path, index: int) -> dict[str, npt.NDArray[Any]]:
    path = Path(root) / DATA_PATH.format(chunk_index=index // CHUNKS_SIZE, episode_index=index)
    with np.load(path) as data:
        out = {k: data[k] for k in data.files}
    out["target_mask"] = unpack_mask(out.pop("target_mask_packed"), out.pop("target_mask_shape"))
    return out


IMAGE_CACHE = "cache/observation.images.u8"


def _image_cache(root: Path, info: dict[str, Any], episodes: int) -> npt.NDArray[np.uint8]:
    """All frames' images as one read-only memmap (frames, cameras, 3, S, S), built from the
    episodes on first use. Random access into compressed archives costs ~6 ms an episode; a
    training batch touches dozens of episodes, the memmap one page each."""
    shape = (int(info["total_frames"]), *info["features"]["observation.images"]["shape"])
    path = root / IMAGE_CACHE
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        # A partial file of its own for every build: two trainings opening a fresh corpus at once
        # each write theirs and the second rename replaces an identical file, instead of one
        # renaming away the file the other is still writing.
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".partial")
        os.close(fd)
        partial = Path(name)
        out = np.lib.format.open_memmap(partial, mode="w+", dtype=np.uint8, shape=shape)
        start = 0
        for e in range(episodes):
            arch = Path(root) / DATA_PATH.format(chunk_index=e // CHUNKS_SIZE, episode_index=e)
            with np.load(arch) as data:
                frames = data["observation.images"]
            out[start : start + len(frames)] = frames
            start += len(frames)
        out.flush()
        del out
        partial.replace(path)  # only a complete cache gets the name
    cache: npt.NDArray[np.uint8] = np.load(path, mmap_mode="r")
    if cache.shape != shape:
        raise ValueError(f"{path} is stale ({cache.shape}, expected {shape}); delete it")
    return cache


class DemoDataset(Dataset[FlowSample]):
    """Every frame of every episode as a ``FlowSample``.

    ``actions`` are the next ``horizon`` action targets from the frame, the last one repeated past
    the episode's end (the arm holds there). ``instruction_mode``: ``"standard"`` the episode's
    instruction; ``"paraphrase"`` one of its paraphrased prompts (Base-L), the same for a frame
    every epoch. States, actions and cues are read into memory when the dataset opens; images
    come from a decompressed memmap under ``cache/`` (built once, ~25 kB a frame).

    ``cue_format`` (the cue-format ablation): ``"gaussian"`` the stored cue, as recorded;
    ``"binary"`` or ``"bbox"`` each episode's cue made again at open time from its stored
    full-resolution mask, through the transform recording used (``image_size`` of
    ``meta/info.json``, the patch that gives the stored cue's grid).
    """

    def __init__(
        self,
        root: Path | str,
        *,
        horizon: int = 16,
        instruction_mode: str = "standard",
        cue_format: str = "gaussian",
    ) -> None:
        self.root = Path(root)
        self.info = read_info(self.root)
        self.episodes = read_episodes(self.root)
        self.horizon = horizon
        if instruction_mode not in ("standard", "paraphrase"):
            raise ValueError(f"instruction_mode {instruction_mode!r}: standard or paraphrase")
        if instruction_mode == "paraphrase" and not all(e["paraphrases"] for e in self.episodes):
            raise ValueError("this dataset has no paraphrased prompts")
        self.instruction_mode = instruction_mode
        if cue_format not in get_args(CueFormat):
            raise ValueError(f"cue_format {cue_format!r}: one of {', '.join(get_args(CueFormat))}")
        self.cue_format = cue_format
        self._transforms: dict[tuple[int, int], PolicyImageTransform] = {}
        self._starts = np.cumsum([0] + [int(e["length"]) for e in self.episodes])
        states, actions, cues = [], [], []
        chunks: list[npt.NDArray[np.float32]] = []
        for e in range(len(self.episodes)):
            path = self.root / DATA_PATH.format(chunk_index=e // CHUNKS_SIZE, episode_index=e)
            with np.load(path) as data:  # members decompress one by one: no images here
                states.append(data["observation.state"])
                actions.append(data["action"])
                if "action_chunk" in data.files:
                    chunks.append(data["action_chunk"])
                cue = data["cue"]
                if cue_format != "gaussian":
                    mask = unpack_mask(data["target_mask_packed"], data["target_mask_shape"])
                    cue = self._cue_from_mask(mask, cue.shape)
                cues.append(cue)
        self._state = np.concatenate(states)
        self._action = np.concatenate(actions)
        self._cue = np.stack(cues)
        # Labelled chunks (DAgger corpora) stand in for the next rows of ``action``; a corpus has
        # them for every episode or for none.
        if chunks and len(chunks) != len(self.episodes):
            raise ValueError(f"{self.root}: action_chunk in {len(chunks)} of its episodes")
        self._chunk = self._chunks_to_horizon(np.concatenate(chunks)) if chunks else None
        self._images = _image_cache(self.root, self.info, len(self.episodes))

    def _chunks_to_horizon(self, chunks: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Stored chunks cut (or padded with their last target) to this dataset's horizon."""
        if chunks.shape[1] >= self.horizon:
            return np.ascontiguousarray(chunks[:, : self.horizon])
        pad = np.repeat(chunks[:, -1:], self.horizon - chunks.shape[1], axis=1)
        return np.concatenate([chunks, pad], axis=1)

    def _cue_from_mask(
        self, mask: npt.NDArray[np.bool_], grid: tuple[int, ...]
    ) -> npt.NDArray[np.float32]:
        """The cue in ``cue_format`` as ``Recorder.ground_truth_cue`` would have made it: the
        policy transform of the full-resolution frame (``RecordConfig.policy_config()``)."""
        size = int(self.info["image_size"])
        if len(grid) != 2 or size % grid[0]:
            raise ValueError(f"a stored cue of shape {grid} is not a grid of {size} px images")
        height, width = mask.shape
        transform = self._transforms.get((width, height))
        if transform is None:
            policy = self.recorded_policy(cue_patch=size // grid[0])
            transform = self._transforms[(width, height)] = policy.image_transform(width, height)
        if transform.grid_shape != grid:
            raise ValueError(f"stored cue grid {grid}, transform grid {transform.grid_shape}")
        config = CueConfig(format=cast(CueFormat, self.cue_format))
        return make_cue(transform, mask, config).astype(np.float32)

    @property
    def view_options(self) -> dict[str, Any]:
        """The policy views the corpus was rendered with (older corpora: letterbox both)."""
        fields = recorded_view_fields(self.info.get("views", {}))
        roi = fields["third_person_roi"]
        return {
            "third_person_roi": None if roi is None else list(roi),
            "wrist_fit": fields["wrist_fit"],
        }

    def recorded_policy(self, cue_patch: int) -> BaseConfig:
        """A policy config with the corpus's image size and views (for its transforms)."""
        fields = recorded_view_fields(self.info.get("views", {}))
        return BaseConfig(image_size=int(self.info["image_size"]), cue_patch=cue_patch, **fields)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(episode, frame) of sample ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        episode = int(np.searchsorted(self._starts, i, side="right") - 1)
        return episode, i - int(self._starts[episode])

    def __getitem__(self, i: int) -> FlowSample:
        episode, frame = self.locate(i)
        meta = self.episodes[episode]
        last = int(self._starts[episode + 1]) - 1
        rows = np.minimum(np.arange(i, i + self.horizon), last)
        instruction = str(meta["instruction"])
        if self.instruction_mode == "paraphrase":
            pool = meta["paraphrases"]
            instruction = str(pool[(episode * 7919 + frame) % len(pool)])
        return FlowSample(
            images=np.array(self._images[i]),
            state=self._state[i].copy(),
            instruction=instruction,
            actions=self._action[rows] if self._chunk is None else self._chunk[i].copy(),
            cue=self._cue[episode].copy(),
            episode=episode,
            deploy_instruction=str(meta["deploy_instruction"]),
        )


def load_demo_dataset(
    root: str, horizon: str = "16", instruction_mode: str = "standard", cue_format: str = "gaussian"
) -> DemoDataset:
    """The ``--dataset cueflow_rt.sim.dataset:load_demo_dataset`` factory (string arguments, as
    ``--dataset-arg key=value`` passes them)."""
    return DemoDataset(
        root, horizon=int(horizon), instruction_mode=instruction_mode, cue_format=cue_format
    )


def recorded_view_fields(views: dict[str, Any]) -> dict[str, Any]:
    """``BaseConfig`` view fields from a corpus's ``views`` entry."""
    roi = views.get("third_person_roi")
    return {
        "third_person_roi": None if roi is None else tuple(int(v) for v in roi),
        "wrist_fit": str(views.get("wrist_fit", "letterbox")),
    }


class JoinedDemoDataset(Dataset[FlowSample]):
    """Several corpora read as one (adapter training: the fine-tuning set and its
    counterfactuals). Episode ids are offset per corpus, so two corpora's episode 0 stay
    distinct episodes for the in-batch negative masking."""

    def __init__(self, parts: list[DemoDataset]) -> None:
        if not parts:
            raise ValueError("JoinedDemoDataset needs at least one corpus")
        formats = sorted({p.cue_format for p in parts})
        if len(formats) > 1:
            raise ValueError(f"the corpora disagree on the cue format: {formats}")
        views = [p.view_options for p in parts]
        if any(v != views[0] for v in views):
            raise ViewConfigError(f"the corpora were recorded with different views: {views}")
        self.parts = parts
        self.cue_format = formats[0]
        self.view_options = views[0]
        self._starts = np.cumsum([0] + [len(p) for p in parts])
        self._episode_offsets = np.cumsum([0] + [len(p.episodes) for p in parts])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, i: int) -> FlowSample:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        sample = self.parts[k][i - int(self._starts[k])]
        sample["episode"] = int(self._episode_offsets[k]) + int(sample["episode"])
        return sample


def load_demo_datasets(
    roots: str,
    horizon: str = "16",
    instruction_mode: str = "standard",
    cue_format: str = "gaussian",
) -> JoinedDemoDataset:
    """``--dataset cueflow_rt.sim.dataset:load_demo_datasets --dataset-arg roots=A,B``
    (``--dataset-arg cue_format=binary``: every corpus in that format)."""
    paths = [r for r in roots.split(",") if r]
    return JoinedDemoDataset(
        [
            DemoDataset(
                p, horizon=int(horizon), instruction_mode=instruction_mode, cue_format=cue_format
            )
            for p in paths
        ]
    )
