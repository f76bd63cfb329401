"""DAgger rounds (Ross et al. 2011) on a corpus's scenes: the policy drives, the
re-planning labeller (``replan.ReplanningExpert``) labels every visited state with the expert's
next chunk from there.

Why: the shipped base is within about 1 cm open loop on the expert's own frames and misses by
about 10 cm closed loop; its errors take it to states no demonstration shows, and late in the
reach it follows its joint state, not its cameras. Labels on the policy's own states (from the
arm's actual joints, with the descent servoed to the handle, and miss -> reopen -> retry) are
the data that shortcut cannot fit.

One rollout: every ``execution_horizon`` steps a chunk is chosen, the expert's label with
probability ``beta`` (so rollouts also get past the states the policy cannot leave yet), else
the policy's chunk on the observation; every step's observation (both cameras at the policy's
resolution, the joint state) is recorded with the labeller's (H, 7) chunk. Kinematics and
rendering only; the cue and its mask are made as for the expert's demonstrations, so the corpus
also serves the adapter.

Resumable: each finished rollout is kept under ``OUT/parts/``; a rerun loads those and runs only
the missing ones, then writes the dataset (``docs/datasets.md``, ``action_chunk`` column).

The scenes are the fine-tuning corpus's by default. ``--corpus pretrain --scenes N`` rolls out N
scenes of the pretraining generator instead (many bag colours and proportions, two or three
bags): rollouts whose close decision is labelled on bags the fine-tuning scenes never show.
``--corpus pretrain_tagged`` does the same with every bag tagged with an order number, and
``--corpus finetune_views`` rolls out fine-tuning scenes seen from a third-person camera placed
anew in each scene (``corpora.VIEWS``).

    python -m cueflow_rt.sim.dagger --base checkpoints/base --scenes-from runs/data/finetune \\
        -o runs/data/dagger --rollouts 2 --beta 0.3
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from cueflow_rt.grounding.instruction import GENERIC_COMMAND
from cueflow_rt.sim.corpora import SEED_BASE, episode_spec
from cueflow_rt.sim.dataset import DatasetWriter, read_episodes
from cueflow_rt.sim.expert import PlanError
from cueflow_rt.sim.record import Demonstration, RecordConfig, Recorder, record_config_for
from cueflow_rt.sim.replan import ReplanningExpert
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.setup import CameraSetup
from cueflow_rt.sim.world import SimWorld

if TYPE_CHECKING:
    from cueflow_rt.steer.predictor import ChunkPredictor, ServedView


class ChunkPolicy(Protocol):
    def reset(self) -> None:
        """Start an episode (re-seed the policy's noise: a rollout does not depend on which
        rollouts ran before it, so a resumed collection equals an uninterrupted one)."""

    def __call__(
        self,
        views: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        instruction: str,
        cue: npt.NDArray[np.float32],
    ) -> npt.ArrayLike:
        """(cameras, 3, S, S) uint8 views, the (7,) state, the episode's instruction and its
        cue on the policy's patch grid -> (H, 7) targets. An unsteered policy ignores the cue."""


PARTS = "parts"
# The scene generators a rollout may draw from (corpora.episode_spec).
SCENE_CORPORA = ("finetune", "pretrain", "pretrain_tagged", "finetune_views")


@dataclass(frozen=True)
class DaggerConfig:
    beta: float = 0.3  # probability that a chunk executed is the expert's label
    execution_horizon: int = 8  # as the evaluation executes chunks
    horizon: int = 16  # label length (the policy's chunk)
    max_steps: int = 300
    seed: int = 0
    corpus: str = "finetune"  # whose scene generator a seed is drawn from (corpora.episode_spec)

    def __post_init__(self) -> None:
        if self.corpus not in SCENE_CORPORA:
            raise ValueError(f"DAgger rolls out {SCENE_CORPORA} scenes, not {self.corpus!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta {self.beta} is not a probability")
        if not 1 <= self.execution_horizon <= self.horizon:
            raise ValueError("execution_horizon must be in 1 .. horizon")


def dagger_rollout(
    corpus_seed: int,
    rollout: int,
    policy: ChunkPolicy,
    recorder: Recorder,
    labeller: ReplanningExpert,
    cameras: CameraSetup,
    config: DaggerConfig,
) -> Demonstration:
    """One rollout of ``config.corpus``'s scene ``corpus_seed`` (raises ``PlanError`` without a
    plan). Its outcome is the policy-and-expert mixture's, recorded whatever it is: a failed
    rollout's states are labelled as well as a successful one's."""
    spec = episode_spec(config.corpus, corpus_seed, cameras)
    scene = spec.scene
    mask, cue = recorder.ground_truth_cue(scene, spec.go_to)
    world = SimWorld(
        scene, recorder.kinematics, recorder.profile, target=spec.go_to, rules=recorder.config.rules
    )
    labeller.reset(scene.world, spec.go_to)
    policy.reset()
    rng = np.random.default_rng([config.seed, corpus_seed, rollout, 97])
    images, states, labels = [], [], []
    pending: list[npt.NDArray[np.float64]] = []
    expert_chunks = policy_chunks = 0
    while world.step_index < config.max_steps:
        views = recorder.observe(scene, world.step_index)
        state = world.arm_position
        label = labeller.label(scene.world, config.horizon)
        images.append(views)
        states.append(state)
        labels.append(label)
        if not pending:
            if rng.random() < config.beta:
                chunk = label
                expert_chunks += 1
            else:
                chunk = np.asarray(policy(views, state.astype(np.float32), spec.instruction, cue))
                policy_chunks += 1
            pending = [np.asarray(a, dtype=np.float64) for a in chunk[: config.execution_horizon]]
        if world.step(pending.pop(0)).done:
            break
    chunks = np.asarray(labels, dtype=np.float32)
    meta: dict[str, object] = {
        "seed": corpus_seed,
        "corpus": "dagger",
        "scene_corpus": config.corpus,
        "rollout": rollout,
        "beta": config.beta,
        "expert_chunks": expert_chunks,
        "policy_chunks": policy_chunks,
        "go_to": spec.go_to,
        "named_target": scene.target,
        "events": list(world.judge.events),
    }
    return Demonstration(
        images=np.stack(images),
        state=np.asarray(states, dtype=np.float32),
        action=chunks[:, 0].copy(),
        target_mask=mask,
        cue=cue,
        instruction=spec.instruction,
        deploy_instruction=GENERIC_COMMAND,
        outcome=world.outcome,
        meta=meta,
        paraphrases=spec.paraphrases,
        action_chunk=chunks,
    )


# -- parts on disk (resume) ---------------------------------------------------------------------


def _part_path(root: Path, seed: int, rollout: int) -> Path:
    return root / PARTS / f"seed{seed}_r{rollout}.npz"


def save_part(path: Path, demo: Demonstration) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = {
        "instruction": demo.instruction,
        "deploy_instruction": demo.deploy_instruction,
        "outcome": demo.outcome.value,
        "meta": demo.meta,
        "paraphrases": list(demo.paraphrases),
    }
    assert demo.action_chunk is not None
    partial = path.with_name(path.stem + ".partial.npz")
    np.savez_compressed(
        partial,
        images=demo.images,
        state=demo.state,
        action=demo.action,
        action_chunk=demo.action_chunk,
        target_mask=demo.target_mask,
        cue=demo.cue,
        text=np.array(json.dumps(text)),
    )
    partial.rename(path)  # only a complete part gets the name


def load_part(path: Path) -> Demonstration:
    with np.load(path) as data:
        text = json.loads(str(data["text"]))
        return Demonstration(
            images=data["images"],
            state=data["state"],
            action=data["action"],
            target_mask=data["target_mask"],
            cue=data["cue"],
            instruction=text["instruction"],
            deploy_instruction=text["deploy_instruction"],
            outcome=Outcome(text["outcome"]),
            meta=dict(text["meta"]),
            paraphrases=tuple(text["paraphrases"]),
            action_chunk=data["action_chunk"],
        )


@dataclass
class DaggerReport:
    rollouts: int = 0
    no_plan: int = 0
    frames: int = 0
    outcomes: dict[str, int] | None = None


def write_dagger_corpus(
    root: Path,
    seeds: list[int],
    policy: ChunkPolicy,
    *,
    rollouts: int = 1,
    config: DaggerConfig | None = None,
    progress: bool = True,
) -> DaggerReport:
    """``rollouts`` rollouts of every scene seed, into the dataset at ``root`` (parts kept)."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.config import load_arm_profile

    cfg = config or DaggerConfig()
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    # The views the policy takes (its image size and view options), when it says.
    view = getattr(policy, "policy_config", None)
    record = RecordConfig() if view is None else record_config_for(view)
    recorder = Recorder(kinematics, profile, record)
    labeller = ReplanningExpert(kinematics, recorder.config.expert, rules=recorder.config.rules)
    cameras = CameraSetup.from_profiles()
    report = DaggerReport(outcomes={})
    jobs = [(s, r) for r in range(rollouts) for s in seeds]
    for seed, r in tqdm(jobs, desc="dagger", unit="rollout", disable=not progress):
        path = _part_path(root, seed, r)
        if path.exists():
            continue
        try:
            demo = dagger_rollout(seed, r, policy, recorder, labeller, cameras, cfg)
        except PlanError:
            report.no_plan += 1
            continue
        save_part(path, demo)
    views = record.policy_config().view_options
    writer = DatasetWriter(
        root, fps=profile.rates.action_hz, corpus="dagger", extra={"views": views}
    )
    for seed, r in jobs:
        path = _part_path(root, seed, r)
        if not path.exists():
            continue
        demo = load_part(path)
        writer.add(demo)
        report.rollouts += 1
        report.frames += demo.length
        assert report.outcomes is not None
        report.outcomes[demo.outcome.value] = report.outcomes.get(demo.outcome.value, 0) + 1
    writer.extra["dagger"] = {
        "beta": cfg.beta,
        "execution_horizon": cfg.execution_horizon,
        "max_steps": cfg.max_steps,
        "scene_corpus": cfg.corpus,
        "rollouts_per_scene": rollouts,
        "no_plan": report.no_plan,
        "outcomes": report.outcomes,
    }
    writer.close()
    return report


def scene_seeds(corpus_root: Path) -> list[int]:
    """The scene seeds of a recorded corpus, in its episode order."""
    return [int(e["seed"]) for e in read_episodes(corpus_root)]


def predictor_policy(base: Path, seed: int = 0, adapter: Path | None = None) -> ChunkPolicy:
    """The base checkpoint as a ``ChunkPolicy`` (one torch thread): unsteered, or steered by
    ``adapter`` as deployment steers it (the standardized command, the episode's cue)."""
    import torch

    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.set_num_threads(1)
    return _PredictorPolicy(ChunkPredictor.from_checkpoints(base, adapter, seed=seed))


class _PredictorPolicy:
    def __init__(self, predictor: ChunkPredictor) -> None:
        self.predictor = predictor

    @property
    def policy_config(self) -> ServedView:
        return self.predictor.base.config

    def reset(self) -> None:
        self.predictor.reset()

    def __call__(
        self,
        views: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        instruction: str,
        cue: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        if self.predictor.adapter is None:
            return self.predictor.predict(views, state, instruction)
        # Steered, the base hears the deployment prompt (the target descriptor removed: System 2
        # passes it on so) and the adapter gets the cue: the states visited are Ours' states.
        return self.predictor.predict(views, state, GENERIC_COMMAND, cue)


def dagger_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cueflow_rt.sim.dagger", description=__doc__)
    parser.add_argument("--base", type=Path, required=True, help="the policy that drives")
    parser.add_argument(
        "--adapter", type=Path, help="steer the driving base with this adapter and the cue"
    )
    scenes = parser.add_mutually_exclusive_group(required=True)
    scenes.add_argument("--scenes-from", type=Path, help="a corpus whose scene seeds to roll out")
    scenes.add_argument(
        "--scenes",
        type=int,
        help="roll out this many scenes of --corpus's generator, from its first training seed up",
    )
    parser.add_argument("--corpus", choices=SCENE_CORPORA, default="finetune",
                        help="the scene generator the seeds are drawn from")  # fmt: skip
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--rollouts", type=int, default=1, help="rollouts per scene")
    parser.add_argument("--beta", type=float, default=DaggerConfig.beta)
    parser.add_argument("--max-steps", type=int, default=DaggerConfig.max_steps)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if (args.out / "meta" / "info.json").exists():
        raise SystemExit(f"{args.out} already holds a dataset")
    config = DaggerConfig(
        beta=args.beta, max_steps=args.max_steps, seed=args.seed, corpus=args.corpus
    )
    if args.scenes_from is not None:
        seeds = scene_seeds(args.scenes_from)
    else:
        seeds = list(range(SEED_BASE[args.corpus], SEED_BASE[args.corpus] + args.scenes))
    report = write_dagger_corpus(
        args.out,
        seeds,
        predictor_policy(args.base, args.seed, args.adapter),
        rollouts=args.rollouts,
        config=config,
        progress=not args.no_progress,
    )
    print(
        f"dagger: {report.rollouts} rollouts, {report.frames} frames, outcomes {report.outcomes},"
        f" {report.no_plan} without a plan -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(dagger_main())
