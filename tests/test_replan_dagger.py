"""The re-planning labeller and DAgger rollouts: labels from the arm's actual state, a servoed
descent, miss -> reopen -> retry, and a resumable corpus with per-frame label chunks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.corpora import episode_spec
from cueflow_rt.sim.dagger import (
    ChunkPolicy,
    DaggerConfig,
    load_part,
    predictor_policy,
    write_dagger_corpus,
)
from cueflow_rt.sim.dataset import DemoDataset
from cueflow_rt.sim.expert import ScriptedExpert
from cueflow_rt.sim.replan import ReplanningExpert
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene
from cueflow_rt.sim.setup import CameraSetup
from cueflow_rt.sim.world import SimWorld

SEED = 2_000_003


@pytest.fixture(scope="module")
def kinematics() -> PiperKinematics:
    return PiperKinematics(load_arm_profile("piper"))


def _scene(seed: int = SEED) -> Scene:
    return episode_spec("finetune", seed, CameraSetup.from_profiles()).scene


def _tcp_to_handle(kinematics: PiperKinematics, scene: Scene) -> npt.NDArray[np.float64]:
    grasp = scene.world.bag(scene.target).grasp_point
    return np.asarray(kinematics.tcp_pose(scene.world.arm.q)[:3, 3] - grasp)


def _run_labeller(
    kinematics: PiperKinematics,
    scene: Scene,
    *,
    push_rad: float = 0.0,
    execute: int = 8,
    max_steps: int = 400,
) -> SimWorld:
    """Execute ``execute`` steps of each label chunk; ``push_rad``: a random joint offset on
    the first half of every chunk (the descent included)."""
    world = SimWorld(scene, kinematics, load_arm_profile("piper"))
    labeller = ReplanningExpert(kinematics)
    labeller.reset(scene.world, scene.target)
    rng = np.random.default_rng(0)
    while world.step_index < max_steps:
        chunk = labeller.label(scene.world, 16)
        offset = np.zeros(7)
        offset[:6] = rng.normal(0.0, push_rad, 6)
        for k, target in enumerate(chunk[:execute]):
            if world.step(target + offset * (k < execute // 2)).done:
                return world
    return world


def test_relabelling_every_chunk_delivers(kinematics: PiperKinematics) -> None:
    assert _run_labeller(kinematics, _scene()).outcome is Outcome.SUCCESS


def test_pushed_off_its_path_in_the_descent_too_it_still_delivers(
    kinematics: PiperKinematics,
) -> None:
    # The scripted expert walks its plan by index and does not come back from pushes in the
    # descent; the labeller re-plans from where the arm is.
    world = _run_labeller(kinematics, _scene(), push_rad=0.05)
    assert world.outcome is Outcome.SUCCESS


def test_in_the_funnel_the_label_servos_to_the_handle(kinematics: PiperKinematics) -> None:
    scene = _scene()
    expert = ScriptedExpert(kinematics)
    plan = expert.reset(scene.world, scene.target)
    above = plan.segments[1].targets[2]  # a few steps into the planned descent
    scene.world.arm.q = above[:6].copy()
    labeller = ReplanningExpert(kinematics)
    labeller.reset(scene.world, scene.target)
    # Move the bag 9 mm sideways (under the re-plan threshold): the reference descent now
    # misses by 9 mm; the servoed label must not.
    bag = scene.world.bag(scene.target)
    bag.pose = bag.pose.translated(np.array([0.0, 0.009, 0.0]))
    chunk = labeller.label(scene.world, 16)
    reached = [kinematics.tcp_pose(t[:6])[:3, 3] for t in chunk if t[6] > 0.05]
    closing = [t for t in chunk if t[6] < 0.01]
    assert closing, "the label closes the gripper at the end of the descent"
    assert np.linalg.norm(reached[-1] - bag.grasp_point) < 0.003


def test_a_miss_reopens_and_retries(kinematics: PiperKinematics) -> None:
    scene = _scene()
    labeller = ReplanningExpert(kinematics)
    plan = labeller.reset(scene.world, scene.target)
    # The arm closed its gripper 4 cm beside the handle: nothing attached.
    q_handle = plan.segments[2].targets[0][:6]
    scene.world.arm.q = q_handle.copy()
    scene.world.arm.q[0] += 0.1
    scene.world.arm.gripper_opening = 0.0
    assert np.linalg.norm(_tcp_to_handle(kinematics, scene)) > 0.03
    chunk = labeller.label(scene.world, 16)
    assert chunk[0, 6] == pytest.approx(labeller.config.open_width_m)
    # ... and from that state, executing labels delivers.
    world = SimWorld(scene, kinematics, load_arm_profile("piper"))
    while world.step_index < 400 and world.outcome is Outcome.RUNNING:
        for target in labeller.label(scene.world, 16)[:8]:
            if world.step(target).done:
                break
    assert world.outcome is Outcome.SUCCESS


def test_label_before_reset_is_an_error(kinematics: PiperKinematics) -> None:
    with pytest.raises(RuntimeError):
        ReplanningExpert(kinematics).label(_scene().world, 16)


class _StillPolicy:
    """A policy that holds the arm where it is (the worst student: it never moves)."""

    def __init__(self) -> None:
        self.calls = 0
        self.resets = 0
        self.cues: list[npt.NDArray[np.float32]] = []

    def reset(self) -> None:
        self.resets += 1

    def __call__(
        self,
        views: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        instruction: str,
        cue: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        self.calls += 1
        assert views.dtype == np.uint8 and views.shape[0] == 2
        self.cues.append(cue)
        return np.repeat(state[None, :], 16, axis=0)


def test_dagger_corpus_labels_the_visited_states_and_resumes(tmp_path: Path) -> None:
    root = tmp_path / "dagger"
    config = DaggerConfig(beta=0.0, max_steps=24)
    policy = _StillPolicy()
    report = write_dagger_corpus(root, [SEED], policy, config=config, progress=False)
    assert report.rollouts == 1 and policy.calls == 3 and policy.resets == 1
    # Every call gets the episode's cue (the one the corpus records), peaked on the cued bag.
    assert all(np.array_equal(c, policy.cues[0]) for c in policy.cues)
    assert policy.cues[0].max() > 0.5
    dataset = DemoDataset(root, horizon=16)
    assert len(dataset) == 24
    sample = dataset[10]
    # The arm never moved, yet every label heads for the bag: the states are the policy's,
    # the labels the expert's from there.
    assert np.allclose(sample["state"], dataset[0]["state"])
    assert np.abs(sample["actions"][-1] - sample["state"]).max() > 0.05
    assert sample["actions"].shape == (16, 7)
    # A rerun keeps the finished part and runs nothing again.
    part = next((root / "parts").glob("*.npz"))
    assert load_part(part).action_chunk is not None
    again = _StillPolicy()
    (root / "meta" / "info.json").unlink()
    write_dagger_corpus(root, [SEED], again, config=config, progress=False)
    assert again.calls == 0


def test_beta_one_is_the_labeller_alone(tmp_path: Path) -> None:
    policy = _StillPolicy()
    config = DaggerConfig(beta=1.0, max_steps=300)
    report = write_dagger_corpus(tmp_path / "d", [SEED], policy, config=config, progress=False)
    assert policy.calls == 0
    assert report.outcomes == {"success": 1}


def test_pretraining_scenes_roll_out_with_their_own_instruction_and_cue(tmp_path: Path) -> None:
    from cueflow_rt.sim.corpora import SEED_BASE, episode_spec
    from cueflow_rt.sim.setup import CameraSetup

    seed = SEED_BASE["pretrain"] + 3
    spec = episode_spec("pretrain", seed, CameraSetup.from_profiles())
    policy = _StillPolicy()
    config = DaggerConfig(beta=1.0, max_steps=300, corpus="pretrain")
    report = write_dagger_corpus(tmp_path / "d", [seed], policy, config=config, progress=False)
    assert report.rollouts == 1 and report.outcomes == {"success": 1}
    demo = load_part(next((tmp_path / "d" / "parts").glob("*.npz")))
    # The pretraining generator's scene: its colour command, the bag it names, its cue.
    assert demo.instruction == spec.instruction and demo.meta["go_to"] == spec.go_to
    assert demo.meta["scene_corpus"] == "pretrain"
    finetune = episode_spec("finetune", seed, CameraSetup.from_profiles())
    assert spec.instruction != finetune.instruction or spec.go_to != finetune.go_to


def test_dagger_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError):
        DaggerConfig(beta=1.5)
    with pytest.raises(ValueError):
        DaggerConfig(execution_horizon=20)
    with pytest.raises(ValueError, match="counterfactual"):
        DaggerConfig(corpus="counterfactual")


def test_a_shorter_horizon_reads_the_head_of_each_labelled_chunk(tmp_path: Path) -> None:
    root = tmp_path / "d"
    write_dagger_corpus(
        root, [SEED], _StillPolicy(), config=DaggerConfig(max_steps=12), progress=False
    )
    full, short = DemoDataset(root, horizon=16), DemoDataset(root, horizon=8)
    assert short[5]["actions"].shape == (8, 7)
    assert np.array_equal(short[5]["actions"], full[5]["actions"][:8])
    longer = DemoDataset(root, horizon=20)[5]["actions"]
    assert np.array_equal(longer[16:], np.repeat(full[5]["actions"][-1:], 4, axis=0))


def test_a_steered_driver_hears_the_deployment_prompt_and_follows_the_cue() -> None:
    checkpoints = Path(__file__).resolve().parents[1] / "checkpoints"
    steered = predictor_policy(checkpoints / "base", adapter=checkpoints / "adapter")
    plain = predictor_policy(checkpoints / "base")
    rng = np.random.default_rng(0)
    views = rng.integers(0, 255, size=(2, 3, 64, 64), dtype=np.uint8)
    state = np.zeros(7, dtype=np.float32)
    left, right = np.zeros((16, 16), np.float32), np.zeros((16, 16), np.float32)
    left[8, 3], right[8, 12] = 1.0, 1.0

    def chunk(
        policy: ChunkPolicy, instruction: str, cue: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        policy.reset()
        return np.asarray(policy(views, state, instruction, cue))

    # Unsteered, the cue is ignored; steered, it moves the chunk and the words do not (the base
    # hears the standardized command whatever the episode's instruction).
    assert np.array_equal(chunk(plain, "pick the bag", left), chunk(plain, "pick the bag", right))
    assert not np.allclose(
        chunk(steered, "pick the bag", left), chunk(steered, "pick the bag", right)
    )
    assert np.array_equal(chunk(steered, "pick the bag", left), chunk(steered, "anything", left))
