"""Target-relabelled states: the frames heading for one bag, named and labelled for the other."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.corpora import command, episode_spec, record_seed
from cueflow_rt.sim.dataset import DatasetWriter, DemoDataset, load_episode, read_episodes
from cueflow_rt.sim.pretrain_objects import bag_word
from cueflow_rt.sim.record import Demonstration, RecordConfig, Recorder
from cueflow_rt.sim.relabel import (
    RelabelError,
    open_frames,
    relabel_main,
    scene_corpus,
    write_relabel_corpus,
)
from cueflow_rt.sim.replan import ReplanningExpert
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.setup import CameraSetup
from cueflow_rt.sim.world import SimWorld

SEED = 2_000_003


@pytest.fixture(scope="module")
def corpora(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A one-episode fine-tuning corpus (the expert, no corrective offsets: its actions replay
    exactly) and its relabel."""
    root = tmp_path_factory.mktemp("relabel")
    source, out = root / "source", root / "relabel"
    profile = load_arm_profile("piper")
    recorder = Recorder(PiperKinematics(profile), profile, RecordConfig())
    demo = record_seed("finetune", SEED, recorder, CameraSetup.from_profiles())
    assert isinstance(demo, Demonstration)
    writer = DatasetWriter(source, fps=15.0, corpus="finetune")
    writer.add(demo)
    writer.close()
    report = write_relabel_corpus(source, out, progress=False)
    assert (report.episodes, report.skipped) == (1, 0)
    return source, out


def test_only_the_frames_before_the_first_close_are_kept(corpora: tuple[Path, Path]) -> None:
    source, out = corpora
    before, after = load_episode(source, 0), load_episode(out, 0)
    n = after["observation.state"].shape[0]
    assert 4 <= n < before["observation.state"].shape[0]
    assert before["observation.state"][n, 6] < 0.07 - 0.005  # the source closes at frame n
    assert np.all(after["observation.state"][:, 6] >= 0.07 - 0.005)
    # Images and states are the source's own frames, unchanged.
    assert np.array_equal(after["observation.images"], before["observation.images"][:n])
    assert np.array_equal(after["observation.state"], before["observation.state"][:n])


def test_the_instruction_names_the_other_bag_and_dropout_never_hides_it(
    corpora: tuple[Path, Path],
) -> None:
    _, out = corpora
    scene = episode_spec("finetune", SEED, CameraSetup.from_profiles()).scene
    meta = read_episodes(out)[0]
    other = next(b for b in scene.world.bags if b.name != scene.target)
    assert meta["go_to"] == other.name and meta["source_target"] == scene.target
    assert meta["instruction"] == command(other.spec.descriptor.value)
    assert meta["deploy_instruction"] == meta["instruction"]
    sample = DemoDataset(out, horizon=16)[0]
    assert sample["deploy_instruction"] == sample["instruction"]
    assert sample["actions"].shape == (16, 7)


def test_from_the_last_frame_beside_the_source_bag_the_labels_deliver_the_other(
    corpora: tuple[Path, Path],
) -> None:
    """Replay the source's actions up to its last open frame (the arm at bag A), then execute the
    relabelled chunk and the labeller after it: the first chunk already leaves A, and B is
    delivered."""
    source, out = corpora
    kinematics = PiperKinematics(load_arm_profile("piper"))
    scene = episode_spec("finetune", SEED, CameraSetup.from_profiles()).scene
    other = next(b.name for b in scene.world.bags if b.name != scene.target)
    first_target = scene.target
    world = SimWorld(scene, kinematics, load_arm_profile("piper"), target=other)
    played = load_episode(source, 0)["action"]
    relabelled = load_episode(out, 0)
    n = relabelled["observation.state"].shape[0]
    for action in played[: n - 1]:
        assert not world.step(action.astype(np.float64)).done
    assert np.allclose(world.arm_position, relabelled["observation.state"][n - 1], atol=1e-4)

    def tcp_to(bag: str) -> float:
        grasp = scene.world.bag(bag).grasp_point
        return float(np.linalg.norm(kinematics.tcp_pose(scene.world.arm.q)[:3, 3] - grasp))

    near_source = tcp_to(first_target)
    for action in relabelled["action_chunk"][n - 1][:8]:
        world.step(action.astype(np.float64))
    assert near_source < 0.01 and tcp_to(first_target) > near_source + 0.02  # it rises off A
    labeller = ReplanningExpert(kinematics)
    labeller.reset(scene.world, other)
    done = False
    while world.step_index < 400 and not done:
        for action in labeller.label(scene.world, 16)[:8]:
            done = world.step(action).done
            if done:
                break
    assert world.outcome is Outcome.SUCCESS


def test_open_frames_counts_up_to_the_first_close() -> None:
    state = np.zeros((6, 7), dtype=np.float32)
    state[:, 6] = [0.07, 0.07, 0.068, 0.06, 0.07, 0.0]
    assert open_frames(state, 0.07, 0.005) == 3
    state[:, 6] = 0.07
    assert open_frames(state, 0.07, 0.005) == 6


def test_only_scenes_whose_expert_goes_to_the_named_bag_are_relabelled(tmp_path: Path) -> None:
    assert scene_corpus({"seed": 1}, "finetune_views") == "finetune_views"
    assert scene_corpus({"seed": 1}, "dagger") == "finetune"
    assert (
        scene_corpus({"seed": 1, "scene_corpus": "pretrain_tagged"}, "dagger") == "pretrain_tagged"
    )
    with pytest.raises(RelabelError, match="counterfactual"):
        scene_corpus({"seed": 1}, "counterfactual")


def test_the_command_exits_2_on_an_existing_output(corpora: tuple[Path, Path]) -> None:
    source, out = corpora
    with pytest.raises(SystemExit) as exit_info:
        relabel_main(["--source", str(source), "-o", str(out)])
    assert exit_info.value.code == 2


def test_a_pretraining_scene_of_three_bags_gives_one_episode_per_other_bag(
    tmp_path: Path,
) -> None:
    cameras = CameraSetup.from_profiles()
    seed = next(
        s
        for s in range(1_000_000, 1_000_050)
        if len(episode_spec("pretrain", s, cameras).scene.world.bags) == 3
    )
    profile = load_arm_profile("piper")
    recorder = Recorder(PiperKinematics(profile), profile, RecordConfig())
    demo = record_seed("pretrain", seed, recorder, cameras)
    assert isinstance(demo, Demonstration)
    writer = DatasetWriter(tmp_path / "source", fps=15.0, corpus="pretrain")
    writer.add(demo)
    writer.close()
    report = write_relabel_corpus(tmp_path / "source", tmp_path / "out", progress=False)
    assert report.episodes == 2
    scene = episode_spec("pretrain", seed, cameras).scene
    named = [bag_word(b) for b in scene.world.bags if b.name != scene.target]
    episodes = read_episodes(tmp_path / "out")
    assert [e["instruction"] for e in episodes] == [command(w) for w in named]
    assert all(e["paraphrases"] == [] for e in episodes)
    first, second = (load_episode(tmp_path / "out", i) for i in range(2))
    assert np.array_equal(first["observation.state"], second["observation.state"])
    assert not np.allclose(first["action_chunk"], second["action_chunk"])  # two plans


def test_a_workspace_crop_corpus_keeps_its_views_and_its_cue_follows_them(tmp_path: Path) -> None:
    """The relabelled cue is the named bag's heatmap through the source's own views (the
    workspace crop here), so image and cue stay aligned."""
    from cueflow_rt.sim.workspace import WORKSPACE_ROI

    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    crop = RecordConfig(third_person_roi=WORKSPACE_ROI, wrist_fit="crop")
    cameras = CameraSetup.from_profiles()
    demo = record_seed("finetune", SEED, Recorder(kinematics, profile, crop), cameras)
    assert isinstance(demo, Demonstration)
    views = crop.policy_config().view_options
    writer = DatasetWriter(tmp_path / "source", fps=15.0, corpus="finetune", extra={"views": views})
    writer.add(demo)
    writer.close()
    write_relabel_corpus(tmp_path / "source", tmp_path / "out", progress=False)
    assert DemoDataset(tmp_path / "out", horizon=16).view_options == views
    scene = episode_spec("finetune", SEED, cameras).scene
    other = next(b.name for b in scene.world.bags if b.name != scene.target)
    _, crop_cue = Recorder(kinematics, profile, crop).ground_truth_cue(scene, other)
    _, letterbox_cue = Recorder(kinematics, profile, RecordConfig()).ground_truth_cue(scene, other)
    relabelled = load_episode(tmp_path / "out", 0)["cue"]
    assert np.allclose(relabelled, crop_cue) and not np.allclose(relabelled, letterbox_cue)
