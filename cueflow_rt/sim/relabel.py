"""Target-relabelled states: a corpus's frames on the way to one bag, labelled for another.

Works on the fine-tuning, viewpoint and pretraining scene generators' corpora and on DAgger
rollouts of them; a scene with three bags gives two relabelled episodes per source episode.

Why: in every demonstration the arm leaves its rest pose towards the named bag, so after the
first few frames the joint state alone says which bag is the target, and a base can fit every
label but the first few without reading the instruction. Measured on held-out setting-I scenes,
a base given the exact training command delivers some bag in about 70 % of episodes and the
wrong one in 43 % (``docs/results/relabel.md``): it does not listen. A relabelled frame keeps
the images and the joint state of a frame that heads for bag A, names bag B in the instruction,
and takes the re-planning labeller's next chunk towards B from that state. Now the state does
not predict the target; only the words do.

Only frames before the gripper first closes are relabelled (afterwards the arm carries A, and
"let go of the bag you hold" is not a task). The labeller reads the scene's ground truth, as it
does for DAgger; it plans kinematics only and renders one full-resolution frame per episode (the
cue of bag B, so the corpus also serves the adapter). The images are the source corpus's own.

Every relabelled episode keeps the named command as its deployment prompt: the generic prompt
("pick up the bag") says nothing that a label towards B could follow from a state heading for
A, so language dropout must never hand it to these frames.

    python -m cueflow_rt.sim.relabel --source runs/data/finetune -o runs/data/relabel_finetune
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from cueflow_rt._rust import CueflowError
from cueflow_rt.sim.corpora import command, episode_spec, prompts_for
from cueflow_rt.sim.dataset import (
    DatasetWriter,
    load_episode,
    read_episodes,
    read_info,
    recorded_view_fields,
)
from cueflow_rt.sim.expert import PlanError
from cueflow_rt.sim.pretrain_objects import bag_word
from cueflow_rt.sim.record import Demonstration, RecordConfig, Recorder
from cueflow_rt.sim.replan import ReplanningExpert
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene
from cueflow_rt.sim.setup import CameraSetup

# The scene generators whose episodes go to the bag their instruction names (a seed names a
# scene of ``corpora.episode_spec``; a DAgger corpus names its generator in ``scene_corpus``).
# Not ``counterfactual``: its expert goes to the bag the instruction does not name.
SCENE_SOURCES = ("finetune", "finetune_views", "pretrain", "pretrain_tagged")


class RelabelError(CueflowError, ValueError):
    """A source corpus that cannot be relabelled (unknown scenes, other views, no frames)."""


@dataclass(frozen=True)
class RelabelConfig:
    horizon: int = 16  # label length (the policy's chunk)
    min_frames: int = 4  # an episode with fewer frames before its first close is left out


@dataclass
class RelabelReport:
    episodes: int = 0
    frames: int = 0
    skipped: int = 0  # source episodes with too few open-gripper frames, or no plan elsewhere


def scene_corpus(episode: dict[str, object], source_corpus: str) -> str:
    """The scene generator an episode's seed belongs to."""
    corpus = str(episode.get("scene_corpus") or source_corpus)
    if source_corpus == "dagger" and "scene_corpus" not in episode:
        corpus = "finetune"  # DAgger corpora that predate the field rolled out these scenes
    if corpus not in SCENE_SOURCES:
        raise RelabelError(f"scenes of {corpus!r} are not relabelled; only {SCENE_SOURCES}")
    return corpus


def open_frames(state: npt.NDArray[np.float32], open_width_m: float, tolerance_m: float) -> int:
    """How many leading frames have the gripper fully open (before the first close)."""
    closing = np.flatnonzero(state[:, 6] < open_width_m - tolerance_m)
    return int(closing[0]) if closing.size else int(state.shape[0])


def other_bags(scene: Scene) -> list[str]:
    """Every bag of the scene but its target, in scene order (one per relabelled episode)."""
    others = [b.name for b in scene.world.bags if b.name != scene.target]
    if not others:
        raise RelabelError("a scene with one bag has no other bag to name")
    return others


def relabel_episode(
    source: Path,
    index: int,
    meta: dict[str, object],
    source_corpus: str,
    recorder: Recorder,
    labeller: ReplanningExpert,
    cameras: CameraSetup,
    config: RelabelConfig,
) -> list[Demonstration]:
    """One source episode's open-gripper frames, named and labelled for each other bag of its
    scene; none where too few frames are open, none for a bag the labeller has no plan to."""
    corpus = scene_corpus(meta, source_corpus)
    scene = episode_spec(corpus, int(str(meta["seed"])), cameras).scene
    episode = load_episode(source, index)
    state = episode["observation.state"]
    expert = recorder.config.expert
    n = open_frames(state, expert.open_width_m, labeller.replan.open_tolerance_m)
    if n < config.min_frames:
        return []
    out = []
    for target in other_bags(scene):
        demo = _relabelled(scene, target, episode, n, bool(meta.get("paraphrases")), recorder,
                           labeller, config)  # fmt: skip
        if demo is not None:
            demo.meta.update(seed=int(str(meta["seed"])), source_corpus=source_corpus,
                             source_episode=index, scene_corpus=corpus)  # fmt: skip
            out.append(demo)
    return out


def _relabelled(
    scene: Scene,
    target: str,
    episode: dict[str, npt.NDArray[Any]],
    n: int,
    paraphrased: bool,
    recorder: Recorder,
    labeller: ReplanningExpert,
    config: RelabelConfig,
) -> Demonstration | None:
    state = episode["observation.state"]
    try:
        labeller.reset(scene.world, target)
        mask, cue = recorder.ground_truth_cue(scene, target)
    except PlanError:
        return None
    arm = scene.world.arm
    rest = (arm.q.copy(), arm.gripper_opening)
    labels = []
    for frame in range(n):
        arm.q = state[frame, :6].astype(np.float64)
        arm.gripper_opening = float(state[frame, 6])
        labels.append(labeller.label(scene.world, config.horizon))
    arm.q, arm.gripper_opening = rest  # the next bag's plan starts from the scene's own pose
    chunks = np.asarray(labels, dtype=np.float32)
    word = bag_word(scene.world.bag(target))
    return Demonstration(
        images=episode["observation.images"][:n],
        state=state[:n].copy(),
        action=chunks[:, 0].copy(),
        target_mask=mask,
        cue=cue,
        instruction=command(word),
        deploy_instruction=command(word),  # never the generic prompt (module docstring)
        outcome=Outcome.RUNNING,  # a prefix of an episode: it ends before any grasp
        meta={"corpus": "relabel", "go_to": target, "source_target": scene.target},
        paraphrases=prompts_for(word) if paraphrased else (),
        action_chunk=chunks,
    )


def write_relabel_corpus(
    source: Path, out: Path, config: RelabelConfig | None = None, progress: bool = True
) -> RelabelReport:
    """Every episode of ``source`` relabelled into the dataset at ``out``."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.config import load_arm_profile

    cfg = config or RelabelConfig()
    info = read_info(source)
    views = info.get("views", {"third_person_roi": None, "wrist_fit": "letterbox"})
    # The new target's cue goes through the views the source's images were cut with.
    record = RecordConfig(image_size=int(info["image_size"]), **recorded_view_fields(views))
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    recorder = Recorder(kinematics, profile, record)
    labeller = ReplanningExpert(kinematics, record.expert, rules=record.rules)
    cameras = CameraSetup.from_profiles()
    corpus = str(info["corpus"])
    writer = DatasetWriter(out, fps=float(info["fps"]), corpus="relabel", extra={"views": views})
    report = RelabelReport()
    episodes = read_episodes(source)
    for index, meta in enumerate(tqdm(episodes, desc="relabel", disable=not progress)):
        demos = relabel_episode(source, index, meta, corpus, recorder, labeller, cameras, cfg)
        report.skipped += not demos
        for demo in demos:
            writer.add(demo)
            report.episodes += 1
            report.frames += demo.length
    if report.episodes == 0:
        raise RelabelError(f"no episode of {source} has {cfg.min_frames} open-gripper frames")
    writer.extra["relabel"] = {"source": str(source), "source_corpus": corpus,
                               "skipped": report.skipped}  # fmt: skip
    writer.close()
    return report


def relabel_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cueflow_rt.sim.relabel", description=__doc__)
    parser.add_argument("--source", type=Path, required=True, help=f"a corpus of {SCENE_SOURCES}")
    parser.add_argument("-o", "--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        report = write_relabel_corpus(args.source, args.out)
    except (RelabelError, FileExistsError) as error:
        parser.exit(2, f"error: {error}\n")
    print(f"{report.episodes} episodes, {report.frames} frames, {report.skipped} skipped")
    return 0


if __name__ == "__main__":
    raise SystemExit(relabel_main())
