"""Open a LeRobot v3.0 dataset directory the way LeRobot 0.4.4 opens it, in an environment other
than the project's (it needs neither torch nor cueflow_rt):

    python scripts/check_lerobot_dataset.py DATASET_DIR

With ``lerobot`` importable it builds ``LeRobotDataset("local/check", root=DIR)`` (hub offline)
and reads the first and last frame of every episode. Without it, it repeats the loader's own
calls with the libraries LeRobot uses: ``pandas.read_parquet`` for ``meta/tasks.parquet`` (the
task string as the index), ``datasets.Dataset.from_parquet`` for the episodes and for the data
with the ``datasets.Features`` LeRobot derives from ``info.json`` (image -> ``Image``, shape (1,)
-> ``Value``, 1-D -> ``Sequence`` of that length), and decodes every image cell. Prints one
JSON line and exits 0 when every check holds.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any


def hf_features(features: dict[str, Any]) -> Any:
    import datasets

    out: dict[str, Any] = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(ft["dtype"]))
        else:
            raise ValueError(f"{key}: shape {shape} is not checked here")
    return datasets.Features(out)


def check_with_lerobot(root: Path) -> dict[str, Any]:
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/check", root=root)
    frames = 0
    for e in range(dataset.meta.total_episodes):
        episode = dataset.meta.episodes[e]
        for i in (episode["dataset_from_index"], episode["dataset_to_index"] - 1):
            item = dataset[i]
            assert int(item["episode_index"]) == e and isinstance(item["task"], str)
            frames += 1
    return {"loader": "lerobot", "frames_read": frames, "episodes": dataset.meta.total_episodes}


def check_with_datasets(root: Path) -> dict[str, Any]:
    import datasets
    import packaging.version
    import pandas as pd

    info = json.loads((root / "meta" / "info.json").read_text())
    assert packaging.version.parse(info["codebase_version"]).major == 3
    assert isinstance(info["fps"], int) and info["fps"] > 0
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and list(tasks["task_index"]) == list(range(len(tasks)))
    episode_files = sorted(str(p) for p in (root / "meta" / "episodes").glob("*/*.parquet"))
    episodes = datasets.Dataset.from_parquet(episode_files)
    features = hf_features(info["features"])
    data_files = sorted(str(p) for p in (root / "data").glob("*/*.parquet"))
    data = datasets.Dataset.from_parquet(data_files, features=features)
    assert len(data) == info["total_frames"] and len(episodes) == info["total_episodes"]
    assert data["index"] == list(range(len(data)))
    images = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    for e, episode in enumerate(episodes):
        rows = range(episode["dataset_from_index"], episode["dataset_to_index"])
        assert all(data[i]["episode_index"] == e for i in (rows[0], rows[-1]))
        task = tasks.iloc[data[rows[0]]["task_index"]].name  # LeRobot's __getitem__ lookup
        assert task in episode["tasks"], (task, episode["tasks"])
    for i in range(len(data)):
        item = data[i]
        for key in images:
            height, width, _ = info["features"][key]["shape"]
            assert item[key].size == (width, height) and item[key].mode == "RGB"
    return {
        "loader": "datasets+pandas",
        "frames": len(data),
        "episodes": len(episodes),
        "tasks": len(tasks),
        "image_features": images,
    }


def main(argv: list[str]) -> int:
    root = Path(argv[0])
    try:
        import lerobot  # noqa: F401
    except ImportError:
        result = check_with_datasets(root)
    else:
        result = check_with_lerobot(root)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
