"""The project's LeRobot reader (``policy/lerobot_dataset.py``, what ``cueflow train adapter
--dataset lerobot:ROOT`` reads) on datasets real LeRobot 0.4.4 writes (run in .venv-lerobot):
``LeRobotDataset.create``, ``add_frame``, ``save_episode``, ``finalize``, with PNG image
features (read back exactly) and with AV1 video features (decoded, so compared loosely)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)
os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from cueflow_rt.policy.lerobot_dataset import LeRobotFormatDataset

CAMERAS = ("observation.images.top", "observation.images.wrist")
LENGTHS = (4, 3)
TASKS = ("pick up the red bag", "put the cube in the box")
SIDE = 32


def write(root: Path, video: bool) -> list[dict[str, np.ndarray]]:
    dtype = "video" if video else "image"
    features = {
        key: {"dtype": dtype, "shape": (SIDE, SIDE, 3), "names": ["height", "width", "channels"]}
        for key in CAMERAS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (7,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    dataset = LeRobotDataset.create("local/written", 15, features, root=root, use_videos=video)
    rng = np.random.default_rng(0)
    frames = []
    for n, task in zip(LENGTHS, TASKS, strict=True):
        for _ in range(n):
            # Smooth images, so that a lossy codec keeps them close.
            base = rng.integers(0, 256, (2, 1, 1, 3)).astype(np.float32)
            ramp = np.linspace(0, 60, SIDE, dtype=np.float32)[None, :, None, None]
            images = np.clip(base + ramp, 0, 255).astype(np.uint8).repeat(SIDE, axis=2)
            frame = {key: images[c] for c, key in enumerate(CAMERAS)}
            frame["observation.state"] = rng.normal(size=7).astype(np.float32)
            frame["action"] = rng.normal(size=7).astype(np.float32)
            frames.append({k: np.array(v) for k, v in frame.items()})
            dataset.add_frame({**frame, "task": task})
        dataset.save_episode()
    dataset.finalize()
    return frames


@pytest.mark.parametrize("video", [False, True], ids=["png", "av1"])
def test_the_reader_opens_what_lerobot_writes(tmp_path: Path, video: bool) -> None:
    frames = write(tmp_path / "ds", video)
    # LeRobot carries no cue: one heatmap per episode comes beside it, as the reader asks.
    cues = np.random.default_rng(1).random((len(LENGTHS), 8, 8)).astype(np.float32)
    np.save(tmp_path / "cues.npy", cues)
    reader = LeRobotFormatDataset(tmp_path / "ds", horizon=3, cues=tmp_path / "cues.npy")
    assert reader.camera_keys == list(CAMERAS) and len(reader) == sum(LENGTHS)
    episodes = [e for e, n in enumerate(LENGTHS) for _ in range(n)]
    for i, frame in enumerate(frames):
        sample = reader[i]
        assert sample["episode"] == episodes[i] and sample["instruction"] == TASKS[episodes[i]]
        np.testing.assert_array_equal(sample["cue"], cues[episodes[i]])
        np.testing.assert_array_equal(sample["state"], frame["observation.state"])
        np.testing.assert_array_equal(sample["actions"][0], frame["action"])
        for c, key in enumerate(CAMERAS):
            got = sample["images"][c]  # (3, H, W) uint8
            want = frame[key].transpose(2, 0, 1)
            assert got.shape == want.shape and got.dtype == np.uint8
            if video:
                assert np.abs(got.astype(int) - want.astype(int)).mean() < 8
            else:
                np.testing.assert_array_equal(got, want)
    # The action chunk stays inside its episode: the last frame repeats at the end.
    last = reader[LENGTHS[0] - 1]["actions"]
    np.testing.assert_array_equal(last, np.stack([frames[LENGTHS[0] - 1]["action"]] * 3))
