"""``cueflow export-lerobot``: a corpus written again in LeRobot's v3.0 layout, checked against
the layout's rules (docs/datasets.md: integer fps, the five default columns, one image feature
per camera, tasks.parquet indexed by the task string, episode ranges) and read back by the
project's LeRobot reader, which an adapter then trains on through a LeRobot policy (the CPU
stand-in). Real ``LeRobotDataset`` is not installed here (see docs/policy.md)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_real.export_corpus import demo
from lerobot_standin import StandinConfig, StandinSmolVLAPolicy

from cueflow_rt.cli import main
from cueflow_rt.policy.lerobot_dataset import LeRobotFormatDataset
from cueflow_rt.sim.dataset import DatasetWriter
from cueflow_rt.sim.lerobot_export import ExportError, export_lerobot, integer_fps
from cueflow_rt.sim.record import Demonstration

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
LENGTHS = (5, 3)
CAMERAS = ["observation.images.third_person", "observation.images.wrist"]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Demonstration]]:
    root = tmp_path_factory.mktemp("corpus")
    demos = [
        demo(1, LENGTHS[0], "give me the red bag"),
        demo(2, LENGTHS[1], "give me the blue bag"),
    ]
    writer = DatasetWriter(root, fps=15.0, corpus="test")
    for d in demos:
        writer.add(d)
    writer.close()
    return root, demos


@pytest.fixture(scope="module")
def exported(
    corpus: tuple[Path, list[Demonstration]], tmp_path_factory: pytest.TempPathFactory
) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    assert main(["export-lerobot", str(corpus[0]), str(out)]) == 0
    return out


def test_the_layout_follows_lerobot_v3(exported: Path) -> None:
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and isinstance(info["fps"], int)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 8, 2)
    features = info["features"]
    for key in CAMERAS:
        assert features[key] == {
            "dtype": "image",
            "shape": [64, 64, 3],
            "names": ["height", "width", "channels"],
        }
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[name]["shape"] == [1]
    assert features["cueflow.cue"] == {"dtype": "float32", "shape": [256], "names": None}
    assert not any("/" in k for k in features)
    # Column types as LeRobot's features map them: image -> {bytes, path} struct, a 1-D vector
    # -> a fixed-size list of its length, shape (1,) -> a scalar.
    table = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    schema = table.schema
    assert schema.field(CAMERAS[0]).type == pa.struct(
        [("bytes", pa.binary()), ("path", pa.string())]
    )
    assert schema.field("action").type == pa.list_(pa.float32(), 7)
    assert schema.field("cueflow.cue").type == pa.list_(pa.float32(), 256)
    assert schema.field("timestamp").type == pa.float32()
    assert schema.field("episode_index").type == pa.int64()
    assert set(schema.names) == set(
        features
    )  # every column declared, every non-video feature stored
    assert pq.ParquetFile(exported / "data/chunk-000/file-000.parquet").num_row_groups == 2
    cols = table.to_pydict()
    assert cols["index"] == list(range(8)) and cols["episode_index"] == [0] * 5 + [1] * 3
    assert cols["frame_index"] == [*range(5), *range(3)]
    np.testing.assert_allclose(cols["timestamp"][:5], np.arange(5) / 15, atol=1e-7)
    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["dataset_from_index"] == [0, 5] and episodes["dataset_to_index"] == [5, 8]
    assert episodes["tasks"] == [["give me the red bag"], ["give me the blue bag"]]
    tasks = pq.read_table(exported / "meta/tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]
    assert tasks.to_pydict() == {
        "task_index": [0, 1],
        "task": ["give me the red bag", "give me the blue bag"],
    }
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert np.asarray(stats[CAMERAS[1]]["mean"]).shape == (3, 1, 1)
    assert (
        0.0
        <= np.asarray(stats[CAMERAS[1]]["min"]).min()
        <= np.asarray(stats[CAMERAS[1]]["max"]).max()
        <= 1.0
    )
    assert len(stats["action"]["q10"]) == 7


def test_the_reader_gets_every_frame_back(
    exported: Path, corpus: tuple[Path, list[Demonstration]]
) -> None:
    _, demos = corpus
    dataset = LeRobotFormatDataset(exported, horizon=4)
    assert dataset.camera_keys == CAMERAS and len(dataset) == 8
    for i, (e, t) in enumerate([(0, f) for f in range(5)] + [(1, f) for f in range(3)]):
        sample = dataset[i]
        np.testing.assert_array_equal(sample["images"], demos[e].images[t])  # PNG is lossless
        np.testing.assert_array_equal(sample["state"], demos[e].state[t])
        np.testing.assert_array_equal(sample["cue"], demos[e].cue)
        assert sample["instruction"] == demos[e].instruction and sample["episode"] == e
        assert sample.get("deploy_instruction") == "give me the bag"
    last = dataset[6]["actions"]  # episode 1, frame 1: frames 1, 2, then 2 repeated
    np.testing.assert_array_equal(last, demos[1].action[[1, 2, 2, 2]])
    masks = np.load(exported / "meta/cueflow_target_masks.npz")
    shape = tuple(masks["1_shape"])
    restored = np.unpackbits(masks["1_packed"])[: int(np.prod(shape))].reshape(shape)
    np.testing.assert_array_equal(restored.astype(bool), demos[1].target_mask)


@pytest.mark.slow
def test_an_adapter_trains_on_the_export_through_a_lerobot_policy(
    exported: Path, tmp_path: Path
) -> None:
    from cueflow_rt.steer.adapter import load_adapter

    torch.manual_seed(0)
    stand_in = StandinSmolVLAPolicy(StandinConfig(camera_keys=tuple(CAMERAS)))
    base = stand_in.save_pretrained(tmp_path / "base")
    out = tmp_path / "adapter"
    argv = ["train", "adapter", "--base", f"lerobot:{base}", "--dataset", f"lerobot:{exported}",
            "--out", str(out), "--steps", "2", "--batch-size", "4", "--warmup-steps", "1"]  # fmt: skip
    assert main(argv) == 0
    assert load_adapter(out).config.cue_grid == (16, 16)


def test_adapter_training_reads_several_exports_as_one(exported: Path, tmp_path: Path) -> None:
    """``--dataset lerobot:A,B`` (a fine-tuning set and its counterfactuals): every sample of
    A, then every sample of B, each read with the policy's camera order."""
    from cueflow_rt.steer.train import _lerobot_inputs

    torch.manual_seed(0)
    stand_in = StandinSmolVLAPolicy(StandinConfig(camera_keys=tuple(reversed(CAMERAS))))
    base = stand_in.save_pretrained(tmp_path / "base")
    one = LeRobotFormatDataset(exported, horizon=stand_in.config.chunk_size)
    args = argparse.Namespace(dataset=f"lerobot:{exported},{exported}", dataset_arg=[])
    joined = _lerobot_inputs(args, base, "cpu")[0]
    assert len(joined) == 2 * len(one)  # type: ignore[arg-type]
    for i in (0, len(one) - 1):
        for sample in (joined[i], joined[len(one) + i]):
            np.testing.assert_array_equal(sample["images"], one[i]["images"][::-1])
            np.testing.assert_array_equal(sample["actions"], one[i]["actions"])


LEROBOT_PYTHON = os.environ.get("CUEFLOW_LEROBOT_PYTHON")


@pytest.mark.skipif(
    not LEROBOT_PYTHON,
    reason="CUEFLOW_LEROBOT_PYTHON names no interpreter with lerobot (or datasets and pandas)",
)
def test_lerobots_loader_opens_the_export(exported: Path) -> None:
    """scripts/check_lerobot_dataset.py in the environment CUEFLOW_LEROBOT_PYTHON names: real
    LeRobotDataset there, or LeRobot's loading calls with datasets and pandas."""
    script = Path(__file__).parents[1] / "scripts" / "check_lerobot_dataset.py"
    assert LEROBOT_PYTHON is not None
    done = subprocess.run(
        [LEROBOT_PYTHON, str(script), str(exported)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result.get("frames", result.get("frames_read")) and result["episodes"] == 2


def test_a_fractional_fps_is_refused(
    corpus: tuple[Path, list[Demonstration]], tmp_path: Path
) -> None:
    assert integer_fps(15.0) == 15
    with pytest.raises(ExportError, match="integer frame rate"):
        integer_fps(12.5)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text("{}")
    with pytest.raises(FileExistsError):
        export_lerobot(corpus[0], tmp_path)
