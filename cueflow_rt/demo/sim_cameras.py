"""The simulator's cameras and rules for the bridge: the embedded default's eyes and judge.

The sim arm follows the real-time arm (:meth:`SimSide.judge` first syncs it: from the in-process
emulator through :class:`~cueflow_rt.sim.realtime.EmulatedArmWorld`, or from the bridge's joint
feedback when the emulator runs elsewhere), then applies the grasp and success rules. The views
are rendered the way the demonstrations were recorded (``render_policy_view`` through the
policy's transform: letterbox, or the cuts the server's :class:`PolicyViews` announce), the full
frame is the third-person camera at its own resolution.

Workstation side: imports the simulator (and so the policy package's configuration).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.cameras import Capture, PolicyViews
from cueflow_rt.bridge.observation_loop import StateSource
from cueflow_rt.grounding.transform import Mode, PolicyImageTransform
from cueflow_rt.sim.realtime import EmulatedArmWorld
from cueflow_rt.sim.render import Renderer, render_policy_view
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene, wrist_camera
from cueflow_rt.sim.world import SimWorld

__all__ = ["SimSide", "feedback_sync"]

Sync = Callable[[float], Outcome]


def feedback_sync(world: SimWorld, states: StateSource) -> Sync:
    """Move the sim arm to the bridge's measured joints (an emulator in another process)."""

    def sync(elapsed_s: float) -> Outcome:
        state = states.state()
        if state is not None:
            world.apply_arm_state(state[:6].astype(np.float64), float(state[6]), elapsed_s)
        return world.outcome

    return sync


def emulator_sync(world: EmulatedArmWorld) -> Sync:
    return world.sync


class SimSide:
    """A :class:`~cueflow_rt.bridge.cameras.CameraRig` and a
    :class:`~cueflow_rt.bridge.observation_loop.TaskJudge` over one simulated scene (use from one
    thread)."""

    def __init__(
        self,
        scene: Scene,
        kinematics: PiperKinematics,
        image_size: int,
        sync: Sync,
        views: PolicyViews | None = None,
    ) -> None:
        self.scene = scene
        self.kinematics = kinematics
        self.renderer = Renderer(kinematics)
        self.image_size = image_size
        self._sync = sync
        self.action_hz = 15.0
        self._elapsed = 0.0
        v = views or PolicyViews()
        k = scene.third_person.intrinsics
        self._tp_transform = PolicyImageTransform(
            k.width, k.height, image_size, image_size, v.cue_patch, roi=v.third_person_roi
        )
        w = scene.wrist_intrinsics
        fit: Mode = "crop" if v.wrist_fit == "crop" else "letterbox"
        self._wrist_transform = PolicyImageTransform(
            w.width, w.height, image_size, image_size, v.cue_patch, fit
        )

    @property
    def step(self) -> int:
        return round(self._elapsed * self.action_hz)

    def judge(self, elapsed_s: float) -> str | None:
        self._elapsed = elapsed_s
        outcome = self._sync(elapsed_s)
        return None if outcome is Outcome.RUNNING else outcome.value

    def capture(self, now: float, *, full_frame: bool) -> Capture:
        world = self.scene.world
        tp = self.scene.third_person.camera(self.step)
        wrist = wrist_camera(self.scene, self.kinematics.flange_pose(world.arm.q))
        views = np.stack(
            [
                render_policy_view(self.renderer, world, tp, self._tp_transform).rgb,
                render_policy_view(self.renderer, world, wrist, self._wrist_transform).rgb,
            ]
        )
        full = self.renderer.render(world, tp).rgb if full_frame else None
        return Capture(views, full)

    def snapshot(self, width: int = 320) -> npt.NDArray[np.uint8]:
        """A reduced third-person frame for people (rendered at the reduced size)."""
        camera = self.scene.third_person.camera(self.step)
        k = camera.intrinsics
        height = round(k.height * width / k.width)
        return self.renderer.render(self.scene.world, camera.with_resolution(width, height)).rgb

    def close(self) -> None:
        pass
