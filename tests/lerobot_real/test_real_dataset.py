"""``cueflow export-lerobot`` opened by real LeRobot 0.4.4 (run in .venv-lerobot):
``LeRobotDataset(repo_id, root=DIR)`` with the hub offline reads every frame of the export back
as the corpus holds it (cameras, state, action, cue, task, indices, timestamps), its episode
metadata and statistics, action chunks through ``delta_timestamps`` as LeRobot's training
asks for them, and batches through a torch DataLoader."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)
os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np
import torch
from export_corpus import CAMERAS, FPS, LENGTHS, TASKS
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from cueflow_rt.sim.record import Demonstration


def frames() -> list[tuple[int, int]]:
    return [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]


def test_lerobot_dataset_reads_every_frame(exported: Path, demos: list[Demonstration]) -> None:
    dataset = LeRobotDataset("local/cueflow-test", root=exported)
    meta = dataset.meta
    assert (meta.total_episodes, meta.total_frames, meta.fps) == (3, sum(LENGTHS), FPS)
    assert len(dataset) == sum(LENGTHS) and dataset.num_episodes == 3
    assert tuple(meta.camera_keys) == CAMERAS and meta.video_keys == []
    assert list(meta.tasks.index) == ["give me the red bag", "give me the blue bag"]
    for i, (e, t) in enumerate(frames()):
        item = dataset[i]
        for c, key in enumerate(CAMERAS):  # PNG is lossless; LeRobot gives CHW float in [0, 1]
            image = item[key]
            assert image.shape == (3, 64, 64) and image.dtype == torch.float32
            pixels = torch.round(image * 255).to(torch.uint8).numpy()
            np.testing.assert_array_equal(pixels, demos[e].images[t, c])
        np.testing.assert_array_equal(item["observation.state"].numpy(), demos[e].state[t])
        np.testing.assert_array_equal(item["action"].numpy(), demos[e].action[t])
        np.testing.assert_array_equal(item["cueflow.cue"].numpy(), demos[e].cue.ravel())
        assert item["task"] == TASKS[e]
        assert (int(item["episode_index"]), int(item["frame_index"]), int(item["index"])) == (
            e,
            t,
            i,
        )
        assert float(item["timestamp"]) == pytest.approx(t / FPS, abs=1e-6)


def test_episodes_and_statistics(exported: Path, demos: list[Demonstration]) -> None:
    meta = LeRobotDataset("local/cueflow-test", root=exported).meta
    starts = np.cumsum([0, *LENGTHS])
    for e in range(3):
        episode = meta.episodes[e]
        assert (episode["dataset_from_index"], episode["dataset_to_index"]) == (
            starts[e],
            starts[e + 1],
        )
        assert episode["tasks"] == [TASKS[e]] and episode["length"] == LENGTHS[e]
    actions = np.concatenate([d.action for d in demos])
    np.testing.assert_allclose(meta.stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    assert meta.stats[CAMERAS[0]]["mean"].shape == (3, 1, 1)


def test_action_chunks_and_batches_as_lerobot_training_asks(
    exported: Path, demos: list[Demonstration]
) -> None:
    horizon = 4
    chunk = {"action": [k / FPS for k in range(horizon)]}
    dataset = LeRobotDataset("local/cueflow-test", root=exported, delta_timestamps=chunk)
    item = dataset[LENGTHS[0] + 1]  # episode 1, frame 1 of 3: frames 1, 2, then padding
    assert item["action"].shape == (horizon, 7)
    np.testing.assert_array_equal(item["action"][:2].numpy(), demos[1].action[1:3])
    assert item["action_is_pad"].tolist() == [False, False, True, True]
    loader = torch.utils.data.DataLoader(dataset, batch_size=5, shuffle=False)
    batch = next(iter(loader))
    assert batch[CAMERAS[1]].shape == (5, 3, 64, 64) and batch["action"].shape == (5, horizon, 7)
    assert batch["task"] == [TASKS[0]] * 5
