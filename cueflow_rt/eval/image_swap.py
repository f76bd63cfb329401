"""The image-swap test: does the predicted grasp follow the cameras or the joint state?

Behaviour cloning's copycat shortcut: late in a reach the joint state alone predicts where the
arm goes next, so a policy can stop looking. This test takes pairs of held-out setting-I scenes
(A, B), drives each with the scripted expert to a probe moment (``steps_before_close`` steps
before the expert closes the gripper, and the first frame as a contrast), and asks the policy
for a chunk from A's joint state with B's camera views (B's arm stands in the same phase of its
own reach). The instruction names A's target bag by its descriptor; the "image's handle" is
B's bag of that descriptor. The chunk's end (the TCP at its last joint target, by forward
kinematics) is the predicted grasp.

Per pair and probe:

- ``follow``: the predicted grasp's shift from A's own prediction (A's views, same noise),
  projected on the line from A's handle to B's handle, as a fraction of that line: 1 when the
  chunk goes wholly where the image says, 0 when it stays where the state was going;
- the predicted grasp's distance to A's handle (the state's) and to B's (the image's).

The report gives medians over pairs, and the share of pairs with ``follow > 0.5``. Pairs whose
two handles lie closer than ``min_separation_m`` are skipped (nothing to tell apart).

    cueflow eval --test image-swap --base checkpoints/base --episodes 24 --out runs/eval/swap
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.protocol import bag_value
from cueflow_rt.grounding.instruction import COMMAND_TEMPLATE
from cueflow_rt.sim.corpora import is_training_seed
from cueflow_rt.sim.expert import Phase, PlanError, ScriptedExpert
from cueflow_rt.sim.record import Recorder, record_config_for
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld

FloatArray = npt.NDArray[np.float64]
STEPS_BEFORE_CLOSE = 12
FIRST_FRAME = "first_frame"
LATE_REACH = "late_reach"


@dataclass(frozen=True)
class Probe:
    """One scene at one moment: what the policy sees, and where the named bag's handle is."""

    seed: int
    descriptor: str  # the instructed bag's descriptor word
    handles: dict[str, FloatArray]  # descriptor -> grasp point (world)
    images: npt.NDArray[np.uint8]
    state: npt.NDArray[np.float32]
    step: int


@dataclass(frozen=True)
class SwapResult:
    state_seed: int
    image_seed: int
    probe: str
    separation_m: float  # between the two handles
    follow: float
    to_state_handle_m: float
    to_image_handle_m: float
    own_to_state_handle_m: float  # A's own prediction (no swap), for reference
    shift_m: float  # how far the swap moved the chunk end, in any direction


def held_out_seeds(first_seed: int, count: int) -> list[int]:
    """``count`` consecutive seeds from ``first_seed``, none of a training corpus."""
    out: list[int] = []
    seed = first_seed
    while len(out) < count:
        if is_training_seed(seed):
            seed += 1_000  # a training span is long: step over it in strides
            continue
        out.append(seed)
        seed += 1
    return out


def _close_step(scene: Scene, expert: ScriptedExpert, recorder: Recorder) -> int:
    """The step at which the expert starts closing the gripper in ``scene`` (mutated)."""
    world = SimWorld(scene, recorder.kinematics, recorder.profile, rules=recorder.config.rules)
    expert.reset(scene.world, scene.target)
    while world.step_index < recorder.config.max_steps:
        target = expert.act(world.arm_position)
        if expert.phase is Phase.CLOSE:
            return world.step_index
        world.step(target)
    raise PlanError(f"scene {scene.seed}: the expert never closed")


def probe_scene(
    seed: int, steps_before_close: int, recorder: Recorder, cameras: CameraSetup
) -> dict[str, Probe]:
    """The scene ``seed`` (setting I, training viewpoint) at its first frame and at
    ``steps_before_close`` steps before the expert's close. Raises ``PlanError``."""
    expert = ScriptedExpert(recorder.kinematics, recorder.config.expert)
    close = _close_step(build_scene(Setting.I, seed, Viewpoint.TRAINING, cameras), expert, recorder)
    late = max(0, close - steps_before_close)
    scene = build_scene(Setting.I, seed, Viewpoint.TRAINING, cameras)
    world = SimWorld(scene, recorder.kinematics, recorder.profile, rules=recorder.config.rules)
    expert.reset(scene.world, scene.target)
    handles = {b.spec.descriptor.value: np.asarray(b.grasp_point) for b in scene.world.bags}
    descriptor = bag_value(scene.target_bag)
    out: dict[str, Probe] = {}
    for step in range(late + 1):
        if step in (0, late):
            name = FIRST_FRAME if step == 0 else LATE_REACH
            images = recorder.observe(scene, world.step_index)
            state = world.arm_position.astype(np.float32)
            out[name] = Probe(seed, descriptor, handles, images, state, step)
        world.step(expert.act(world.arm_position))
    out.setdefault(LATE_REACH, out[FIRST_FRAME])
    return out


class ChunkEndModel:
    """A base checkpoint's chunk end as a TCP position (same noise for every call)."""

    def __init__(self, base: Path | str, kinematics: PiperKinematics) -> None:
        from cueflow_rt.steer.predictor import ChunkPredictor

        self.predictor = ChunkPredictor.from_checkpoints(base)
        self.kinematics = kinematics

    def grasp(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32], word: str
    ) -> FloatArray:
        self.predictor.reset()
        chunk = self.predictor.predict(images, state, COMMAND_TEMPLATE.format(target=f"{word} bag"))
        return np.asarray(self.kinematics.tcp_pose(chunk[-1, :6].astype(np.float64))[:3, 3])


class GraspModel(Protocol):
    def grasp(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32], word: str
    ) -> FloatArray:
        """The predicted grasp (TCP position, world) from these views and this state."""


def swap_pair(model: GraspModel, a: Probe, b: Probe, probe: str) -> SwapResult | None:
    """A's state with B's images (None when B has no bag of A's descriptor)."""
    h_state = a.handles[a.descriptor]
    h_image = b.handles.get(a.descriptor)
    if h_image is None:
        return None
    own = model.grasp(a.images, a.state, a.descriptor)
    swapped = model.grasp(b.images, a.state, a.descriptor)
    line = h_image - h_state
    follow = float((swapped - own) @ line / float(line @ line))
    return SwapResult(
        state_seed=a.seed,
        image_seed=b.seed,
        probe=probe,
        separation_m=float(np.linalg.norm(line)),
        follow=follow,
        to_state_handle_m=float(np.linalg.norm(swapped - h_state)),
        to_image_handle_m=float(np.linalg.norm(swapped - h_image)),
        own_to_state_handle_m=float(np.linalg.norm(own - h_state)),
        shift_m=float(np.linalg.norm(swapped - own)),
    )


def run_image_swap(
    base: Path | str,
    *,
    pairs: int,
    first_seed: int,
    steps_before_close: int = STEPS_BEFORE_CLOSE,
    min_separation_m: float = 0.08,
    progress: bool = True,
) -> list[SwapResult]:
    """Up to ``pairs`` pairs (A_i, A_{i+1}) of held-out scenes, both probes each."""
    from tqdm import tqdm

    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    recorder = Recorder(kinematics, profile)
    cameras = CameraSetup.from_profiles()
    model = ChunkEndModel(base, kinematics)
    wanted = record_config_for(model.predictor.base.config)
    if wanted != recorder.config:
        recorder = Recorder(kinematics, profile, wanted)
    probes: list[dict[str, Probe]] = []
    seeds = iter(held_out_seeds(first_seed, 10 * pairs + 10))
    results: list[SwapResult] = []
    bar = tqdm(total=pairs, desc="image swap", unit="pair", disable=not progress)
    for seed in seeds:
        if len(results) >= 2 * pairs:
            break
        try:
            probes.append(probe_scene(seed, steps_before_close, recorder, cameras))
        except PlanError:
            continue
        if len(probes) < 2:
            continue
        a, b = probes[-2], probes[-1]
        far = a[LATE_REACH].handles[a[LATE_REACH].descriptor]
        near = b[LATE_REACH].handles.get(a[LATE_REACH].descriptor)
        if near is None or float(np.linalg.norm(far - near)) < min_separation_m:
            continue
        for name in (LATE_REACH, FIRST_FRAME):
            result = swap_pair(model, a[name], b[name], name)
            if result is not None:
                results.append(result)
        bar.update(1)
    bar.close()
    return results


def median_or_nan(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def share_or_nan(flags: list[bool]) -> float:
    return float(np.mean(flags)) if flags else float("nan")


@dataclass(frozen=True)
class ProbeSummary:
    """The swapped pairs of one probe (a moment of the episode), as medians; NaN without pairs."""

    pairs: int
    median_follow: float
    share_following_image: float  # pairs with follow > 0.5
    median_to_state_handle_cm: float
    median_to_image_handle_cm: float
    median_own_to_state_handle_cm: float
    median_separation_cm: float
    median_shift_cm: float

    def to_json(self) -> dict[str, float]:
        # Every figure a float, the count too: the row is one kind of number in the file.
        return {k: float(v) for k, v in asdict(self).items()}


def summarize(results: list[SwapResult]) -> dict[str, ProbeSummary]:
    """Per probe (late reach, first frame)."""
    out: dict[str, ProbeSummary] = {}
    for probe in (LATE_REACH, FIRST_FRAME):
        rs = [r for r in results if r.probe == probe]
        out[probe] = ProbeSummary(
            pairs=len(rs),
            median_follow=median_or_nan([r.follow for r in rs]),
            share_following_image=share_or_nan([r.follow > 0.5 for r in rs]),
            median_to_state_handle_cm=100 * median_or_nan([r.to_state_handle_m for r in rs]),
            median_to_image_handle_cm=100 * median_or_nan([r.to_image_handle_m for r in rs]),
            median_own_to_state_handle_cm=100
            * median_or_nan([r.own_to_state_handle_m for r in rs]),
            median_separation_cm=100 * median_or_nan([r.separation_m for r in rs]),
            median_shift_cm=100 * median_or_nan([r.shift_m for r in rs]),
        )
    return out


def markdown(summary: dict[str, ProbeSummary], base: str, steps_before_close: int) -> str:
    lines = [
        f"image swap ({base}): A's joint state, B's camera views; the chunk end's shift toward "
        "B's handle as a fraction of the A-to-B handle line (1 = follows the image, 0 = the state)",
        "",
        "| probe | pairs | median follow | follows image (> 0.5) | to state's handle (cm) "
        "| to image's handle (cm) | no swap: to own handle (cm) | handles apart (cm) "
        "| swap moved the chunk end (cm) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    names = {
        LATE_REACH: f"{steps_before_close} steps before the close",
        FIRST_FRAME: "first frame",
    }
    for probe, row in summary.items():
        lines.append(
            f"| {names[probe]} | {row.pairs} | {row.median_follow:.2f} "
            f"| {100 * row.share_following_image:.0f} % "
            f"| {row.median_to_state_handle_cm:.1f} | {row.median_to_image_handle_cm:.1f} "
            f"| {row.median_own_to_state_handle_cm:.1f} | {row.median_separation_cm:.1f} "
            f"| {row.median_shift_cm:.1f} |"
        )
    return "\n".join(lines)


def image_swap_main(
    base: Path, pairs: int, first_seed: int, out: Path, *, progress: bool = True
) -> str:
    results = run_image_swap(base, pairs=pairs, first_seed=first_seed, progress=progress)
    summary = summarize(results)
    text = markdown(summary, str(base), STEPS_BEFORE_CLOSE)
    out.mkdir(parents=True, exist_ok=True)
    (out / "image_swap.md").write_text(text + "\n")
    report = {
        "summary": {probe: row.to_json() for probe, row in summary.items()},
        "pairs": [asdict(r) for r in results],
    }
    (out / "image_swap.json").write_text(json.dumps(report, indent=1) + "\n")
    return text
