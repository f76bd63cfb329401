"""One closed-loop episode: what a method sees, what it does, whether the bag was delivered.

The method gets the raw user instruction and the full-resolution first frame once (System 2's
input), then at every chunk only the policy's camera views and the joint state; it returns an
(H, 7) chunk of joint targets in raw units, of which the first ``execution_horizon`` are executed
at the action rate (synchronous chunking). The world is stepped fast, through the same smoother
the robot bridge uses, and judged by the simulator's rules.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene
from cueflow_rt.sim.world import SimWorld


class ChunkMethod(Protocol):
    """A method under evaluation (Base, Ours, a baseline, or the scripted expert as a check)."""

    def begin(
        self, scene: Scene, first_frame: npt.NDArray[np.uint8], instruction: str
    ) -> str | None:
        """Start an episode; a string is a refusal (e.g. System 2 found nothing): no motion."""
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

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.SUCCESS


def run_episode(
    scene: Scene,
    method: ChunkMethod,
    recorder: Recorder,
    instruction: str,
    *,
    execution_horizon: int = 8,
    max_steps: int = 400,
) -> EpisodeResult:
    """Roll one episode of ``scene`` (mutated in place) out with ``method``."""
    first_frame = recorder.renderer.render(scene.world, scene.third_person.camera(0)).rgb
    refusal = method.begin(scene, first_frame, instruction)
    if refusal is not None:
        return EpisodeResult(None, 0, 0, refusal)
    world = SimWorld(scene, recorder.kinematics, recorder.profile, rules=recorder.config.rules)
    chunks, closest = 0, float("inf")

    def result(outcome: Outcome) -> EpisodeResult:
        return EpisodeResult(outcome, world.step_index, chunks, None, closest)

    while world.step_index < max_steps:
        state = world.arm_position.astype(np.float32)
        actions = method.chunk(recorder.observe(scene, world.step_index), state)
        if actions.ndim != 2 or actions.shape[1] != 7 or not np.isfinite(actions).all():
            raise ValueError(f"method returned an invalid chunk of shape {actions.shape}")
        chunks += 1
        for target in actions[:execution_horizon]:
            done = world.step(target).done
            closest = min(closest, _distance_to_target(scene, recorder, world))
            if done or world.step_index >= max_steps:
                break
        if world.outcome is not Outcome.RUNNING:
            return result(world.outcome)
    # Out of steps before the rules decided: the episode's own time budget ran out.
    return result(Outcome.TIMEOUT)


def _distance_to_target(scene: Scene, recorder: Recorder, world: SimWorld) -> float:
    bag = scene.target_bag
    grasp = bag.grasp_point
    tcp = recorder.kinematics.tcp_pose(world.world.arm.q)[:3, 3]
    return float(np.linalg.norm(grasp - tcp))
