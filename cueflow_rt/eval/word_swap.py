"""The word-swap test: does the base's chunk follow the instruction's colour word?

Setting I's two training bags differ only in the word that names them (``black``, ``plastic``),
and every demonstration leaves the same rest pose, so at the first frame nothing but the word
can tell the base which bag to reach for. This test takes held-out setting-I scenes, drives each
with the scripted expert to the first frame and to a moment late in the reach (as the
image-swap test does, ``image_swap.probe_scene``), and asks the base for two chunks from the
same views, state and noise: one with the command naming the scene's target, one naming the
other training bag.

Per scene and probe:

- ``follow``: the chunk end's shift between the two words, projected on the line from the
  target's handle to the other bag's, as a fraction of that line: 1 when naming the other bag
  sends the chunk wholly there, 0 when the word changes nothing;
- ``own_nearer``: whether the chunk for the target's own word ends nearer its handle than the
  other bag's.

At the first frame a base that reads the word has ``follow`` near the expert's (its chunk of 16
steps covers part of the way; the report gives the expert's figure beside the base's). Late in
the reach a base may keep its heading (the joint state says where it was going); that is the
copycat shortcut again, and a lower ``follow`` there is expected of any base.

    cueflow eval --test word-swap --base checkpoints/base --episodes 40 --out runs/eval/word_swap
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.image_swap import (
    FIRST_FRAME,
    LATE_REACH,
    STEPS_BEFORE_CLOSE,
    ChunkEndModel,
    FloatArray,
    GraspModel,
    Probe,
    held_out_seeds,
    median_or_nan,
    probe_scene,
    share_or_nan,
)
from cueflow_rt.sim.expert import PlanError
from cueflow_rt.sim.record import Recorder, record_config_for
from cueflow_rt.sim.setup import CameraSetup

TRAINING_WORDS = ("black", "plastic")  # setting I's two bags, as the commands name them
EXPERT = "expert"  # the probe name of the expert's reference rows


@dataclass(frozen=True)
class WordSwapResult:
    seed: int
    probe: str
    separation_m: float  # between the two handles
    follow: float
    own_nearer: bool
    shift_m: float  # how far the other word moved the chunk end, in any direction


def word_swap(model: GraspModel, probe: Probe, name: str) -> WordSwapResult:
    own_word = probe.descriptor
    other_word = next(w for w in TRAINING_WORDS if w != own_word)
    own_handle, other_handle = probe.handles[own_word], probe.handles[other_word]
    own = model.grasp(probe.images, probe.state, own_word)
    other = model.grasp(probe.images, probe.state, other_word)
    line = other_handle - own_handle
    return WordSwapResult(
        seed=probe.seed,
        probe=name,
        separation_m=float(np.linalg.norm(line)),
        follow=float((other - own) @ line / float(line @ line)),
        own_nearer=_nearer(own, own_handle, other_handle),
        shift_m=float(np.linalg.norm(other - own)),
    )


def _nearer(point: FloatArray, mine: FloatArray, theirs: FloatArray) -> bool:
    return float(np.linalg.norm(point - mine)) < float(np.linalg.norm(point - theirs))


def run_word_swap(
    model: GraspModel,
    recorder: Recorder,
    *,
    scenes: int,
    first_seed: int,
    steps_before_close: int = STEPS_BEFORE_CLOSE,
    with_expert: bool = True,
    progress: bool = True,
) -> list[WordSwapResult]:
    """Both probes of ``scenes`` held-out setting-I scenes (the expert must have a plan), and
    with ``with_expert`` the expert's plan at each first frame (probe ``"expert"``)."""
    from tqdm import tqdm

    cameras = CameraSetup.from_profiles()
    results: list[WordSwapResult] = []
    done = 0
    bar = tqdm(total=scenes, desc="word swap", unit="scene", disable=not progress)
    for seed in held_out_seeds(first_seed, 10 * scenes + 10):
        if done >= scenes:
            break
        try:
            probes = probe_scene(seed, steps_before_close, recorder, cameras)
        except PlanError:
            continue
        if not all(w in probes[FIRST_FRAME].handles for w in TRAINING_WORDS):
            continue
        for name in (FIRST_FRAME, LATE_REACH):
            results.append(word_swap(model, probes[name], name))
        if with_expert:
            reference = ExpertChunkEnd(recorder, cameras, seed)
            results.append(word_swap(reference, probes[FIRST_FRAME], EXPERT))
        done += 1
        bar.update(1)
    bar.close()
    return results


class ExpertChunkEnd:
    """The scripted expert's chunk end for a word: where its plan to that bag is after one
    chunk's steps from the probe's state (the reference the base's ``follow`` is read against).
    Only defined at the first frame, where the expert plans from rest."""

    def __init__(
        self, recorder: Recorder, cameras: CameraSetup, seed: int, horizon: int = 16
    ) -> None:
        from cueflow_rt.sim.expert import ScriptedExpert
        from cueflow_rt.sim.scene import Setting, Viewpoint
        from cueflow_rt.sim.setup import build_scene

        self.recorder, self.horizon = recorder, horizon
        self.scene = build_scene(Setting.I, seed, Viewpoint.TRAINING, cameras)
        self.expert = ScriptedExpert(recorder.kinematics, recorder.config.expert)

    def grasp(self, images: object, state: object, word: str) -> FloatArray:
        bag = next(b for b in self.scene.world.bags if b.spec.descriptor.value == word)
        plan = self.expert.reset(self.scene.world, bag.name)
        targets = [t for segment in plan.segments for t in segment.targets]
        end = targets[min(self.horizon, len(targets)) - 1]
        return np.asarray(self.recorder.kinematics.tcp_pose(end[:6])[:3, 3])


@dataclass(frozen=True)
class WordSwapSummary:
    scenes: int
    median_follow: float
    share_following_word: float  # follow > 0.5
    share_own_nearer: float
    median_shift_cm: float
    median_separation_cm: float

    def to_json(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def summarize(results: list[WordSwapResult], probe: str) -> WordSwapSummary:
    rs = [r for r in results if r.probe == probe]
    return WordSwapSummary(
        scenes=len(rs),
        median_follow=median_or_nan([r.follow for r in rs]),
        share_following_word=share_or_nan([r.follow > 0.5 for r in rs]),
        share_own_nearer=share_or_nan([r.own_nearer for r in rs]),
        median_shift_cm=100 * median_or_nan([r.shift_m for r in rs]),
        median_separation_cm=100 * median_or_nan([r.separation_m for r in rs]),
    )


def markdown(rows: dict[str, WordSwapSummary], base: str, steps_before_close: int) -> str:
    lines = [
        f"word swap ({base}): one scene's views, state and noise, the command naming the "
        "target or the other training bag; follow = the chunk end's shift toward the other "
        "bag's handle as a fraction of the handle-to-handle line (1 = follows the word, 0 = "
        "the word changes nothing)",
        "",
        "| row | scenes | median follow | follows the word (> 0.5) | own word ends nearer its "
        "bag | the word moved the chunk end (cm) | handles apart (cm) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    names = {
        FIRST_FRAME: "base, first frame",
        LATE_REACH: f"base, {steps_before_close} steps before the close",
        EXPERT: "expert's plan, first frame",
    }
    for key, row in rows.items():
        lines.append(
            f"| {names[key]} | {row.scenes} | {row.median_follow:.2f} "
            f"| {100 * row.share_following_word:.0f} % | {100 * row.share_own_nearer:.0f} % "
            f"| {row.median_shift_cm:.1f} | {row.median_separation_cm:.1f} |"
        )
    return "\n".join(lines)


def word_swap_main(
    base: Path, scenes: int, first_seed: int, out: Path, *, progress: bool = True
) -> str:
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    model = ChunkEndModel(base, kinematics)
    recorder = Recorder(kinematics, profile, record_config_for(model.predictor.base.config))
    results = run_word_swap(model, recorder, scenes=scenes, first_seed=first_seed,
                            progress=progress)  # fmt: skip
    rows = {name: summarize(results, name) for name in (FIRST_FRAME, LATE_REACH, EXPERT)}
    text = markdown(rows, str(base), STEPS_BEFORE_CLOSE)
    out.mkdir(parents=True, exist_ok=True)
    (out / "word_swap.md").write_text(text + "\n")
    report = {
        "summary": {key: row.to_json() for key, row in rows.items()},
        "scenes": [asdict(r) for r in results],
    }
    (out / "word_swap.json").write_text(json.dumps(report, indent=1) + "\n")
    return text
