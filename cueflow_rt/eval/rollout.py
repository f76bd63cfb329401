"""One closed-loop episode: what a method sees, what it does, whether the bag was delivered.

The method gets the raw user instruction and the full-resolution first frame once (System 2's
input), then at every chunk only the policy's camera views and the joint state; it returns an
(H, 7) chunk of joint targets in raw units, of which the first ``execution_horizon`` are executed
at the action rate (synchronous chunking). The world is stepped fast, through the same smoother
the robot bridge uses, and judged by the simulator's rules.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt.eval.episode import CloseEvent
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.rules import Outcome, jaw_misalignment_deg
from cueflow_rt.sim.scene import Scene
from cueflow_rt.sim.world import SimWorld


class ChunkMethod(Protocol):
    """A method under evaluation (Base, Ours, a baseline, or the scripted expert as a check)."""

    def begin(
        self,
        scene: Scene,
        first_frame: npt.NDArray[np.uint8],
        instruction: str,
        cue_instruction: str | None = None,
    ) -> str | None:
        """Start an episode; a string is a refusal (e.g. System 2 found nothing): no motion.

        ``cue_instruction`` (the cue-swap test only): ground the cue from this instruction,
        which names another bag, while the policy's words come from ``instruction``. Methods
        without a cue ignore it."""
        ...

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        """(cameras, 3, S, S) uint8 views and the (7,) state -> (H, 7) joint targets."""
        ...


@dataclass(frozen=True)
class EpisodeResult:
    outcome: Outcome | None  # None when the method refused before moving
    steps: int
    chunks: int
    refusal: str | None = None
    # Reaching precision (ground truth, diagnostics only): the closest the TCP came to the
    # instructed bag's grasp point. Most failures of the feasibility study were near misses.
    closest_approach_m: float = float("inf")
    first_grasp: str | None = None  # the first bag the gripper closed on
    delivered: tuple[str, ...] = ()  # bags in the crate at the end
    moved: bool = False  # reactivity test: the target was moved during the episode
    # Target selection (diagnostics): the closest the TCP came to any other bag's grasp point.
    # A policy that heads between two bags has both distances alike.
    closest_other_m: float = float("inf")
    first_close: CloseEvent | None = None  # the gripper's first close with nothing held
    # Closes that caught nothing: two or more mean the policy opened again and retried.
    missed_closes: int = 0

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.SUCCESS


# Called after every action step with the world and the step index (the reactivity test moves
# the target bag from here); returns whether it changed the scene.
Perturbation = Callable[[SimWorld, int], bool]


def run_episode(
    scene: Scene,
    method: ChunkMethod,
    recorder: Recorder,
    instruction: str,
    *,
    execution_horizon: int = 8,
    max_steps: int = 400,
    cue_instruction: str | None = None,
    judged_target: str | None = None,
    perturb: Perturbation | None = None,
) -> EpisodeResult:
    """Roll one episode of ``scene`` (mutated in place) out with ``method``.

    ``judged_target`` is the bag whose delivery counts as success (default: the scene's
    instructed target; the cue-swap test judges the cued bag)."""
    first_frame = recorder.renderer.render(scene.world, scene.third_person.camera(0)).rgb
    refusal = method.begin(scene, first_frame, instruction, cue_instruction)
    if refusal is not None:
        return EpisodeResult(None, 0, 0, refusal)
    target = judged_target or scene.target
    world = SimWorld(
        scene, recorder.kinematics, recorder.profile, target=target, rules=recorder.config.rules
    )
    chunks, closest, closest_other = 0, float("inf"), float("inf")
    first_grasp: str | None = None
    first_close: CloseEvent | None = None
    missed_closes = 0
    moved = False

    def result(outcome: Outcome) -> EpisodeResult:
        delivered = tuple(world.world.delivered)
        return EpisodeResult(
            outcome,
            world.step_index,
            chunks,
            None,
            closest,
            first_grasp,
            delivered,
            moved,
            closest_other,
            first_close,
            missed_closes,
        )

    # Scripted methods that never look at the views (``uses_images = False``) get a blank array
    # instead of two renders per step.
    blank = None if getattr(method, "uses_images", True) else _blank_views(recorder)
    while world.step_index < max_steps:
        state = world.arm_position.astype(np.float32)
        views = recorder.observe(scene, world.step_index) if blank is None else blank
        actions = method.chunk(views, state)
        if actions.ndim != 2 or actions.shape[1] != 7 or not np.isfinite(actions).all():
            raise ValueError(f"method returned an invalid chunk of shape {actions.shape}")
        chunks += 1
        for action in actions[:execution_horizon]:
            was_open = _open_and_empty(world, recorder)
            done = world.step(action).done
            closed_now = was_open and _closed(world, recorder)
            if first_close is None and closed_now:
                first_close = _close_event(scene, target, recorder, world)
            if closed_now and world.world.attached_bag is None:
                missed_closes += 1
            if first_grasp is None and world.world.attached_bag is not None:
                first_grasp = world.world.attached_bag
            closest = min(closest, _distance_to_target(scene, target, recorder, world))
            closest_other = min(closest_other, _distance_to_others(scene, target, recorder, world))
            if perturb is not None and not done:
                moved = perturb(world, world.step_index) or moved
            if done or world.step_index >= max_steps:
                break
        if world.outcome is not Outcome.RUNNING:
            return result(world.outcome)
    # Out of steps before the rules decided: the episode's own time budget ran out.
    return result(Outcome.TIMEOUT)


def _blank_views(recorder: Recorder) -> npt.NDArray[np.uint8]:
    size = recorder.config.policy_config().image_size
    return np.zeros((2, 3, size, size), dtype=np.uint8)


def _closed(world: SimWorld, recorder: Recorder) -> bool:
    return recorder.config.rules.is_closed(world.world.arm.gripper_opening)


def _open_and_empty(world: SimWorld, recorder: Recorder) -> bool:
    return world.world.attached_bag is None and not _closed(world, recorder)


def _close_event(scene: Scene, target: str, recorder: Recorder, world: SimWorld) -> CloseEvent:
    tcp = Pose.from_matrix(recorder.kinematics.tcp_pose(world.world.arm.q))
    bag = scene.world.bag(target)
    offset = tcp.position - bag.grasp_point
    return CloseEvent(
        step=world.step_index,
        distance_m=float(np.linalg.norm(offset)),
        jaw_deg=jaw_misalignment_deg(tcp, bag),
        height_m=float(offset[2]),
    )


def _distance_to_others(scene: Scene, target: str, recorder: Recorder, world: SimWorld) -> float:
    tcp = recorder.kinematics.tcp_pose(world.world.arm.q)[:3, 3]
    others = [b.grasp_point for b in scene.world.bags if b.name != target]
    return min((float(np.linalg.norm(g - tcp)) for g in others), default=float("inf"))


def _distance_to_target(scene: Scene, target: str, recorder: Recorder, world: SimWorld) -> float:
    grasp = scene.world.bag(target).grasp_point
    tcp = recorder.kinematics.tcp_pose(world.world.arm.q)[:3, 3]
    return float(np.linalg.norm(grasp - tcp))
