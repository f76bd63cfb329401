"""The cue format (gaussian / binary / bbox) end to end: the reader makes binary and bbox cues
again from the stored mask, training records the format in the adapter's config, and every
method that grounds a cue for an adapter builds it in that format."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any, get_args

import numpy as np
import numpy.typing as npt
import pytest
import torch

from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.grounding.cue import CueConfig, CueFormat, make_cue
from cueflow_rt.grounding.system2 import CueReady, ground_instruction
from cueflow_rt.policy import CueflowVLA, save_base, tiny_base_config
from cueflow_rt.policy.config import BaseConfig, config_from_dict
from cueflow_rt.policy.datasets import resolve_dataset
from cueflow_rt.sim.dataset import (
    DatasetWriter,
    DemoDataset,
    JoinedDemoDataset,
    load_demo_datasets,
    load_episode,
)
from cueflow_rt.sim.record import Demonstration
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.steer import AdapterConfig, CueAdapter, load_adapter, save_adapter
from cueflow_rt.steer.adapter import cue_config_for
from cueflow_rt.steer.config import CUE_FORMATS
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)

SOURCE_W, SOURCE_H = 160, 120  # the "full-resolution" first frame of the tiny corpus
FRAMES = 3
REPO = Path(__file__).resolve().parents[1]


def l_shaped_mask(dx: int) -> npt.NDArray[np.bool_]:
    """An L (so that binary, bbox and gaussian cues all differ), moved right by dx pixels."""
    mask = np.zeros((SOURCE_H, SOURCE_W), dtype=bool)
    mask[30:80, 20 + dx : 40 + dx] = True
    mask[65:80, 40 + dx : 90 + dx] = True
    return mask


def write_corpus(root: Path, image_size: int, cue_patch: int, episodes: int = 2) -> Path:
    """A minimal corpus written the way recording writes one (``Recorder.ground_truth_cue``:
    the cue from the first frame's mask through ``BaseConfig.image_transform``), except that
    the stored cue is a gaussian with sigma 1.5 patches: a reader that made the gaussian cue
    again (sigma 1) instead of reading it would be caught."""
    policy = BaseConfig(image_size=image_size, cue_patch=cue_patch)
    transform = policy.image_transform(SOURCE_W, SOURCE_H)
    rng = np.random.default_rng(0)
    writer = DatasetWriter(root, fps=15.0, corpus="tiny")
    for e in range(episodes):
        mask = l_shaped_mask(30 * e)
        writer.add(
            Demonstration(
                images=rng.integers(0, 255, (FRAMES, 2, 3, image_size, image_size), np.uint8),
                state=rng.normal(size=(FRAMES, 7)).astype(np.float32),
                action=rng.normal(size=(FRAMES, 7)).astype(np.float32),
                target_mask=mask,
                cue=make_cue(transform, mask, CueConfig(sigma_patches=1.5)).astype(np.float32),
                instruction="give me the black bag",
                deploy_instruction="give me the bag",
                outcome=Outcome.SUCCESS,
            )
        )
    writer.close()
    return root


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny base's sizes: 32 px images, 4 px patches (an 8 x 8 cue grid)."""
    return write_corpus(tmp_path_factory.mktemp("tiny_corpus"), 32, 4)


# ---- the reader ----------------------------------------------------------------------------


@pytest.mark.parametrize("cue_format", ["binary", "bbox"])
@pytest.mark.parametrize(("image_size", "cue_patch"), [(32, 4), (32, 2), (64, 4)])
def test_reader_makes_the_cue_again_from_the_stored_mask(
    tmp_path: Path, cue_format: CueFormat, image_size: int, cue_patch: int
) -> None:
    root = write_corpus(tmp_path / "corpus", image_size, cue_patch)
    dataset = DemoDataset(root, cue_format=cue_format)
    assert dataset.cue_format == cue_format
    transform = BaseConfig(image_size=image_size, cue_patch=cue_patch).image_transform(
        SOURCE_W, SOURCE_H
    )
    cues = []
    for e in range(len(dataset.episodes)):
        stored = load_episode(root, e)
        expected = make_cue(transform, stored["target_mask"], CueConfig(format=cue_format))
        for frame in range(FRAMES):
            cue = dataset[e * FRAMES + frame]["cue"]
            assert cue.dtype == np.float32 and cue.shape == stored["cue"].shape
            np.testing.assert_array_equal(cue, expected)
        assert set(np.unique(expected)) == {0.0, 1.0}
        assert not np.array_equal(expected, stored["cue"])  # not the stored gaussian
        cues.append(expected)
    assert not np.array_equal(cues[0], cues[1])  # each episode its own mask


def test_binary_and_bbox_cues_differ_on_an_l_shaped_mask(tiny_root: Path) -> None:
    binary = DemoDataset(tiny_root, cue_format="binary")[0]["cue"]
    bbox = DemoDataset(tiny_root, cue_format="bbox")[0]["cue"]
    assert binary.sum() < bbox.sum()  # the L leaves part of its box empty
    assert np.all(bbox >= binary)


def test_gaussian_is_the_stored_cue_bit_for_bit(tiny_root: Path) -> None:
    default, explicit = DemoDataset(tiny_root), DemoDataset(tiny_root, cue_format="gaussian")
    assert default.cue_format == explicit.cue_format == "gaussian"
    for e in range(len(default.episodes)):
        stored = load_episode(tiny_root, e)["cue"]
        for dataset in (default, explicit):
            cue = dataset[e * FRAMES]["cue"]
            assert cue.dtype == stored.dtype and cue.tobytes() == stored.tobytes()


def test_an_unknown_cue_format_is_refused(tiny_root: Path) -> None:
    with pytest.raises(ValueError, match="cue_format 'heatmap'"):
        DemoDataset(tiny_root, cue_format="heatmap")
    with pytest.raises(ValueError, match="cue_format"):
        load_demo_datasets(str(tiny_root), cue_format="Binary")


def test_the_factories_take_the_format_as_a_dataset_arg(tiny_root: Path) -> None:
    config = tiny_base_config()
    single = resolve_dataset(
        "cueflow_rt.sim.dataset:load_demo_dataset",
        config,
        {"root": str(tiny_root), "cue_format": "bbox"},
    )
    assert isinstance(single, DemoDataset) and single.cue_format == "bbox"
    joined = resolve_dataset(
        "cueflow_rt.sim.dataset:load_demo_datasets",
        config,
        {"roots": f"{tiny_root},{tiny_root}", "cue_format": "binary"},
    )
    assert isinstance(joined, JoinedDemoDataset) and joined.cue_format == "binary"
    expected = DemoDataset(tiny_root, cue_format="binary")[0]["cue"]
    np.testing.assert_array_equal(joined[len(joined) // 2]["cue"], expected)  # the second part


def test_joined_corpora_must_agree_on_the_format(tiny_root: Path) -> None:
    parts = [DemoDataset(tiny_root), DemoDataset(tiny_root, cue_format="binary")]
    with pytest.raises(ValueError, match="cue format"):
        JoinedDemoDataset(parts)


# ---- the adapter's config ------------------------------------------------------------------


def test_adapter_config_without_the_field_means_gaussian(tmp_path: Path) -> None:
    shipped = json.loads((REPO / "checkpoints/adapter/config.json").read_text())
    old = shipped["config"]
    assert "cue_format" not in old  # saved before the field existed
    config = config_from_dict(AdapterConfig, old)
    assert config.cue_format == "gaussian"
    assert load_adapter(REPO / "checkpoints/adapter").config.cue_format == "gaussian"
    with pytest.raises(ValueError, match="cue format"):
        config_from_dict(AdapterConfig, dict(old, cue_format="heatmap"))
    # A saved format comes back.
    save_adapter(tmp_path / "adapter", CueAdapter(replace(config, cue_format="bbox")))
    saved = json.loads((tmp_path / "adapter" / "config.json").read_text())
    assert saved["config"]["cue_format"] == "bbox"
    assert load_adapter(tmp_path / "adapter").config.cue_format == "bbox"


def test_the_formats_are_the_grounding_ones() -> None:
    assert set(CUE_FORMATS) == set(get_args(CueFormat))
    assert cue_config_for(None) == CueConfig()


def test_train_adapter_records_the_datasets_format(tiny_root: Path, tmp_path: Path) -> None:
    from cueflow_rt.steer.train import train_adapter_main

    torch.manual_seed(0)
    base_dir = tmp_path / "base"
    save_base(base_dir, CueflowVLA(tiny_base_config()))
    common = ["--base", str(base_dir), "--steps", "1", "--batch-size", "4", "--warmup-steps", "1"]
    common += ["--dataset", "cueflow_rt.sim.dataset:load_demo_datasets"]
    horizon = tiny_base_config().horizon
    common += ["--dataset-arg", f"roots={tiny_root}", "--dataset-arg", f"horizon={horizon}"]
    argv = [*common, "--dataset-arg", "cue_format=binary", "--out", str(tmp_path / "binary")]
    assert train_adapter_main(argv) == 0
    assert load_adapter(tmp_path / "binary").config.cue_format == "binary"
    assert train_adapter_main([*common, "--out", str(tmp_path / "gaussian")]) == 0
    assert load_adapter(tmp_path / "gaussian").config.cue_format == "gaussian"


# ---- grounding at evaluation and deployment --------------------------------------------------


@pytest.fixture(scope="module")
def scene_frame() -> tuple[Any, npt.NDArray[np.uint8], str]:
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.sim.render import Renderer
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0)
    )
    instruction = f"give me the {scene.target_bag.spec.descriptor.value} bag"
    return scene, frame.rgb, instruction


def steered_predictor(cue_format: str) -> ChunkPredictor:
    torch.manual_seed(0)
    base = CueflowVLA(tiny_base_config())
    config = AdapterConfig.for_policy(base.spec, base.config.cue_grid, cue_format=cue_format)
    return ChunkPredictor(base, CueAdapter(config), seed=0)


def expected_cue(
    predictor: ChunkPredictor, frame: npt.NDArray[np.uint8], instruction: str, fmt: CueFormat
) -> npt.NDArray[np.float32]:
    transform = predictor.base.config.image_transform(frame.shape[1], frame.shape[0])
    result = ground_instruction(frame, instruction, OfflineBackend(), transform, CueConfig(fmt))
    assert isinstance(result, CueReady)
    return np.asarray(result.cue, dtype=np.float32)


@pytest.mark.parametrize("cue_format", ["binary", "bbox"])
def test_eval_methods_ground_in_the_adapters_format(
    scene_frame: tuple[Any, npt.NDArray[np.uint8], str], cue_format: CueFormat
) -> None:
    from cueflow_rt.eval.latency import PredictorMethod
    from cueflow_rt.eval.methods import PolicyMethod

    scene, frame, instruction = scene_frame
    predictor = steered_predictor(cue_format)
    expected = expected_cue(predictor, frame, instruction, cue_format)
    assert set(np.unique(expected)) == {0.0, 1.0}
    method = PolicyMethod(predictor, OfflineBackend())
    assert method.begin(scene, frame, instruction) is None
    assert method._cue is not None
    np.testing.assert_array_equal(method._cue, expected)
    latency = PredictorMethod(predictor, OfflineBackend())
    assert latency.begin(scene, frame, instruction) is None
    assert latency.cue is not None
    np.testing.assert_array_equal(latency.cue, expected)


def test_a_gaussian_adapter_still_gets_a_gaussian_cue(
    scene_frame: tuple[Any, npt.NDArray[np.uint8], str],
) -> None:
    from cueflow_rt.eval.methods import PolicyMethod

    scene, frame, instruction = scene_frame
    predictor = steered_predictor("gaussian")
    method = PolicyMethod(predictor, OfflineBackend())
    assert method.begin(scene, frame, instruction) is None
    assert method._cue is not None
    np.testing.assert_array_equal(
        method._cue, expected_cue(predictor, frame, instruction, "gaussian")
    )
    assert not set(np.unique(method._cue)) <= {0.0, 1.0}


def test_the_service_grounds_in_the_adapters_format(
    scene_frame: tuple[Any, npt.NDArray[np.uint8], str],
) -> None:
    from cueflow_rt.runtime.service import CueSteeredPolicy

    _, frame, instruction = scene_frame
    predictor = steered_predictor("binary")
    config = predictor.base.config
    view = config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    reply = CueSteeredPolicy(predictor, OfflineBackend()).infer(
        {
            "observation/images": np.stack([view, view]).astype(np.uint8),
            "observation/state": np.zeros(7, np.float32),
            "prompt": instruction,
            "task/id": "t",
            "task/first_frame": frame,
        }
    )
    assert reply["grounding"]["status"] == "ready"
    expected = expected_cue(predictor, frame, instruction, "binary")
    np.testing.assert_array_equal(reply["cue"], expected)
    assert set(np.unique(reply["cue"])) == {0.0, 1.0}
