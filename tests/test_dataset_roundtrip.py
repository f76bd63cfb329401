"""Demonstrations written to disk and read back as the policy's FlowSamples."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.grounding.instruction import GENERIC_COMMAND
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.data import collate_samples
from cueflow_rt.policy.datasets import resolve_dataset
from cueflow_rt.sim.corpora import episode_spec, generate
from cueflow_rt.sim.dataset import DatasetWriter, DemoDataset, load_episode, read_info
from cueflow_rt.sim.pretrain_objects import ColouredBagSpec
from cueflow_rt.sim.record import Demonstration, Recorder
from cueflow_rt.sim.setup import CameraSetup

CONFIG = BaseConfig()


@pytest.fixture(scope="module")
def demos() -> dict[str, Demonstration]:
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    cameras = CameraSetup.from_profiles()
    recorder = Recorder(kinematics, profile)
    out = {}
    for corpus in ("finetune", "counterfactual", "pretrain"):
        out[corpus] = next(generate(corpus, 1, recorder, cameras, first_seed=17, progress=False))
    return out


@pytest.fixture(scope="module")
def root(demos: dict[str, Demonstration], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("demos")
    writer = DatasetWriter(path, fps=15.0, corpus="test")
    writer.add(demos["finetune"])
    writer.add(demos["counterfactual"])
    writer.close()
    return path


def test_round_trip_keeps_every_array(root: Path, demos: dict[str, Demonstration]) -> None:
    for index, name in enumerate(("finetune", "counterfactual")):
        demo, data = demos[name], load_episode(root, index)
        assert np.array_equal(data["observation.images"], demo.images)
        assert np.array_equal(data["observation.state"], demo.state)
        assert np.array_equal(data["action"], demo.action)
        assert np.array_equal(data["target_mask"], demo.target_mask)
        assert np.array_equal(data["cue"], demo.cue)
        assert np.allclose(data["timestamp"][1], 1 / 15)
    info = read_info(root)
    assert info["total_episodes"] == 2
    assert info["total_frames"] == demos["finetune"].length + demos["counterfactual"].length
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 7 and stats["action"]["count"] == [info["total_frames"]]


def test_samples_match_the_policy_interface(root: Path) -> None:
    dataset = resolve_dataset(
        "cueflow_rt.sim.dataset:load_demo_dataset", CONFIG, {"root": str(root)}
    )
    assert isinstance(dataset, DemoDataset)
    sample = dataset[3]
    size = CONFIG.image_size
    assert sample["images"].shape == (CONFIG.num_cameras, 3, size, size)
    assert sample["images"].dtype == np.uint8
    assert sample["state"].shape == (CONFIG.state_dim,)
    assert sample["actions"].shape == (CONFIG.horizon, CONFIG.action_dim)
    assert sample["cue"].shape == CONFIG.cue_grid and sample["cue"].dtype == np.float32
    assert sample["deploy_instruction"] == GENERIC_COMMAND
    batch = collate_samples([dataset[i] for i in (0, 1, len(dataset) - 1)])
    assert batch.episode.tolist() == [0, 0, 1]


def test_action_chunks_are_the_next_targets(root: Path) -> None:
    dataset = DemoDataset(root, horizon=8)
    episode = load_episode(root, 0)
    n = len(episode["action"])
    assert np.array_equal(dataset[2]["actions"], episode["action"][2:10])
    assert np.array_equal(dataset[2]["images"], episode["observation.images"][2])
    second = load_episode(root, 1)
    assert np.array_equal(dataset[n + 4]["images"], second["observation.images"][4])
    assert np.array_equal(dataset[n + 4]["cue"], second["cue"])
    last = dataset[n - 1]["actions"]  # past the end the arm holds the last target
    assert np.array_equal(last, np.repeat(episode["action"][-1:], 8, axis=0))
    # The state is the arm before the step; the expert's first target starts from it.
    assert np.allclose(dataset[0]["state"], episode["observation.state"][0])


def test_paraphrase_mode_gives_the_base_l_prompts(
    root: Path, demos: dict[str, Demonstration]
) -> None:
    dataset = DemoDataset(root, instruction_mode="paraphrase")
    seen = {dataset[i]["instruction"] for i in range(0, 60)}
    assert seen <= set(demos["finetune"].paraphrases)
    assert len(seen) > 1
    named = demos["finetune"].meta["named_target"]
    word = "black" if named == "bag_black" else "plastic"
    assert all(word in s for s in seen)


def _peak(cue: np.ndarray) -> tuple[int, int]:
    r, c = np.unravel_index(int(np.argmax(cue)), cue.shape)
    return int(r), int(c)


def test_counterfactual_goes_to_the_cued_bag(demos: dict[str, Demonstration]) -> None:
    cf, ft = demos["counterfactual"], demos["finetune"]
    assert cf.meta["seed"] == ft.meta["seed"]  # the same scene
    assert cf.instruction == ft.instruction  # naming the same bag
    assert cf.meta["go_to"] != cf.meta["named_target"] == ft.meta["go_to"]
    events = cf.meta["events"]
    assert isinstance(events, list)
    assert any(f"grasp {cf.meta['go_to']}" in e for e in events)
    # The cue sits on the bag the expert went to, not on the one the instruction names.
    assert _peak(cf.cue) != _peak(ft.cue)
    assert not np.any(cf.target_mask & ft.target_mask)
    assert cf.outcome.value == "success"


def test_pretraining_bags_are_never_the_fine_tuning_ones(demos: dict[str, Demonstration]) -> None:
    demo = demos["pretrain"]
    word = demo.instruction.split()[3]
    assert word not in ("black", "plastic")
    assert demo.meta["go_to"] == f"bag_{word}"
    cameras = CameraSetup.from_profiles()
    for seed in range(30):
        spec = episode_spec("pretrain", seed, cameras)
        words = [b.spec.colour_word for b in spec.scene.world.bags]  # type: ignore[attr-defined]
        assert all(isinstance(b.spec, ColouredBagSpec) for b in spec.scene.world.bags)
        assert all(b.spec.tag_value is None for b in spec.scene.world.bags)
        assert len(set(words)) == len(words) and not {"black", "plastic"} & set(words)
        assert spec.go_to in [b.name for b in spec.scene.world.bags]
        assert spec.instruction.split()[3] in words


def test_tagged_pretraining_scenes_tag_every_bag_and_show_the_tags() -> None:
    from dataclasses import replace

    from cueflow_rt.sim.pretrain_objects import PRETRAIN_COLOURS
    from cueflow_rt.sim.render import Renderer

    cameras = CameraSetup.from_profiles()
    renderer = Renderer(PiperKinematics.from_profile("piper"))
    for seed in range(1_500_000, 1_500_006):
        spec = episode_spec("pretrain_tagged", seed, cameras)
        bags = spec.scene.world.bags
        values = [b.spec.tag_value for b in bags]
        assert sorted(v for v in values if v is not None) == sorted(set(values)) and all(values)
        assert set(values) <= {1, 2, 3}
        words = [b.spec.colour_word for b in bags]  # type: ignore[attr-defined]
        assert set(words) <= set(PRETRAIN_COLOURS)  # never setting III's light blue
        camera = spec.scene.third_person.camera(0)
        tagged = renderer.render(spec.scene.world, camera).rgb
        for bag in bags:
            bag.spec = replace(bag.spec, tag_value=None)
        plain = renderer.render(spec.scene.world, camera).rgb
        assert int((tagged != plain).any(axis=-1).sum()) > 50, seed  # the tags are drawn


def test_joined_corpora_keep_their_episodes_apart(root: Path) -> None:
    joined = resolve_dataset(
        "cueflow_rt.sim.dataset:load_demo_datasets", CONFIG, {"roots": f"{root},{root}"}
    )
    single = DemoDataset(root)
    assert len(joined) == 2 * len(single)  # type: ignore[arg-type]
    first, second = joined[0], joined[len(single)]
    np.testing.assert_array_equal(first["images"], second["images"])
    assert first["episode"] == 0
    assert second["episode"] == len(single.episodes)  # offset: a different episode id
    with pytest.raises(IndexError):
        joined[2 * len(single)]


def test_viewpoint_draws_stay_in_their_range_and_hold_the_mobile_base() -> None:
    from cueflow_rt.sim.scene import VIEWPOINTS, Viewpoint, ViewpointRange

    views = ViewpointRange()
    rng = np.random.default_rng(0)
    draws = [views.draw(rng) for _ in range(500)]
    shifts = np.array([d.shift_xyz_m for d in draws])
    assert (np.abs(shifts) <= np.asarray(views.shift_xyz_m)).all()
    assert (shifts.min(axis=0) < 0).all() and (shifts.max(axis=0) > 0).all()  # both signs
    assert max(abs(d.shift_yaw_rad) for d in draws) <= views.shift_yaw_rad
    assert max(abs(d.shift_pitch_rad) for d in draws) <= views.shift_pitch_rad
    mobile = VIEWPOINTS[Viewpoint.MOBILE_BASE]
    assert (np.abs(mobile.shift_xyz_m) < np.asarray(views.shift_xyz_m)).all()
    assert abs(mobile.shift_yaw_rad) < views.shift_yaw_rad
    assert abs(mobile.shift_pitch_rad) < views.shift_pitch_rad


def test_viewpoint_corpus_moves_only_the_third_person_camera() -> None:
    from cueflow_rt.sim.corpora import SEED_BASE, is_training_seed

    cameras = CameraSetup.from_profiles()
    first = SEED_BASE["finetune_views"]
    assert is_training_seed(first)
    moved = []
    for seed in range(first, first + 8):
        views = episode_spec("finetune_views", seed, cameras)
        plain = episode_spec("finetune", seed, cameras)
        again = episode_spec("finetune_views", seed, cameras)
        assert views.scene.target == plain.scene.target and views.go_to == plain.go_to
        assert views.instruction == plain.instruction and views.paraphrases == plain.paraphrases
        for a, b in zip(views.scene.world.bags, plain.scene.world.bags, strict=True):
            np.testing.assert_array_equal(a.pose.matrix(), b.pose.matrix())
        np.testing.assert_array_equal(views.scene.world.arm.q, plain.scene.world.arm.q)
        pose, plain_pose = views.scene.third_person.pose, plain.scene.third_person.pose
        np.testing.assert_array_equal(pose.position, again.scene.third_person.pose.position)
        moved.append(float(np.linalg.norm(pose.position - plain_pose.position)))
        camera = views.scene.third_person.camera(0)
        uv, _ = camera.project(np.stack([b.grasp_point for b in views.scene.world.bags]))
        size = (camera.intrinsics.width, camera.intrinsics.height)
        assert ((uv >= 0) & (uv < np.asarray(size))).all(), seed  # every handle in view
    assert min(moved) > 0 and max(moved) > 0.04  # placed anew, by centimetres


def test_dagger_rolls_out_the_viewpoint_corpus() -> None:
    from cueflow_rt.sim.dagger import DaggerConfig

    assert DaggerConfig(corpus="finetune_views").corpus == "finetune_views"


def test_two_builders_of_one_image_cache_both_finish(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two trainings opening a fresh corpus at once each build the image cache: the second,
    started while the first is still writing, must not take the first one's file away."""
    import cueflow_rt.sim.dataset as dataset

    fresh = tmp_path / "corpus"
    shutil.copytree(root, fresh, ignore=shutil.ignore_patterns("cache"))
    info = read_info(fresh)
    episodes = int(info["total_episodes"])
    real_load = np.load
    started: list[str] = []

    def load_and_race(file: Any, *args: Any, **kwargs: Any) -> Any:
        if not started and str(file).endswith(".npz"):
            started.append(str(file))  # the other builder runs whole inside this one's first read
            dataset._image_cache(fresh, info, episodes)
        return real_load(file, *args, **kwargs)

    monkeypatch.setattr(np, "load", load_and_race)
    cache = dataset._image_cache(fresh, info, episodes)
    assert started, "the race was not staged"
    frames = [load_episode(root, e)["observation.images"] for e in range(episodes)]
    assert np.array_equal(cache, np.concatenate(frames))
    assert not list((fresh / "cache").glob("*.partial"))
