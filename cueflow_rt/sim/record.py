"""Recording one expert demonstration: what the policy would have seen, and what the expert did.

Observations are pixels and joint state only: both cameras rendered at the policy's resolution
(through the transform the policy applies, ``BaseConfig.image_transform``: letterbox, or the
workspace crop and the wrist crop when the view options ask for them) and the arm's 7-value
state. The ground truth enters twice, both labelled as such: the expert's plan, and the
first frame's target mask (from the renderer's id buffer, the oracle) that the cue is built from,
on the full-resolution frame System 2 would get, exactly as the runtime grounds an episode once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile
from cueflow_rt.grounding.cue import CueConfig, make_cue
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.sim.expert import ExpertConfig, Phase, PlanError, ScriptedExpert
from cueflow_rt.sim.render import Renderer, render_policy_view
from cueflow_rt.sim.rules import GraspRules, Outcome
from cueflow_rt.sim.scene import Scene, wrist_camera
from cueflow_rt.sim.world import SimWorld

CAMERAS = ("third_person", "wrist")


@dataclass(frozen=True)
class RecordConfig:
    image_size: int = BaseConfig().image_size
    cue_patch: int = BaseConfig().cue_patch
    cue: CueConfig = field(default_factory=CueConfig)
    max_steps: int = 400  # 26.7 s at 15 Hz; the expert needs about 8 s
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    rules: GraspRules = field(default_factory=GraspRules)
    # DART-style corrective demonstrations (Laskey et al. 2017): the arm executes the expert's
    # target plus a slowly varying joint offset while the label stays the expert's clean target,
    # so the data shows how to come back from the small errors a policy makes. Offsets act only
    # on free moves (reach, carry) and fade while the expert waits for the arm; 0 disables.
    action_noise_rad: float = 0.0  # stationary standard deviation per joint
    action_noise_correlation: float = 0.9  # per step (an AR(1) process: about 0.7 s)
    noise_seed: int = 0
    # The policy's view options (``BaseConfig.third_person_roi``, ``BaseConfig.wrist_fit``).
    third_person_roi: tuple[int, int, int, int] | None = None
    wrist_fit: str = "letterbox"

    def policy_config(self) -> BaseConfig:
        return BaseConfig(
            image_size=self.image_size,
            cue_patch=self.cue_patch,
            third_person_roi=self.third_person_roi,
            wrist_fit=self.wrist_fit,
        )


def record_config_for(view: object) -> RecordConfig:
    """Recording (or evaluation) that renders the views a served policy takes: its image size,
    cue patch and view options (a LeRobot base has no view options: letterbox)."""
    roi = getattr(view, "third_person_roi", None)
    return RecordConfig(
        image_size=int(getattr(view, "image_size")),  # noqa: B009 - any served view
        cue_patch=int(getattr(view, "cue_patch")),  # noqa: B009
        third_person_roi=None
        if roi is None
        else (int(roi[0]), int(roi[1]), int(roi[2]), int(roi[3])),
        wrist_fit=str(getattr(view, "wrist_fit", "letterbox")),
    )


@dataclass(eq=False)
class Demonstration:
    images: npt.NDArray[np.uint8]  # (T, cameras, 3, S, S)
    state: npt.NDArray[np.float32]  # (T, 7) before each action
    action: npt.NDArray[np.float32]  # (T, 7) the joint target sent at each step
    target_mask: npt.NDArray[np.bool_]  # (H, W) the cued bag in the full-res first frame
    cue: npt.NDArray[np.float32]  # (rows, cols)
    instruction: str
    deploy_instruction: str
    outcome: Outcome
    meta: dict[str, object] = field(default_factory=dict)
    paraphrases: tuple[str, ...] = ()
    # (T, H, 7) a label chunk per frame (DAgger: the re-planning labeller's next H targets from
    # the visited state); None: the chunk is the next H rows of ``action``, as the expert ran it.
    action_chunk: npt.NDArray[np.float32] | None = None

    @property
    def length(self) -> int:
        return int(self.state.shape[0])


class Recorder:
    """Renders, steps and records episodes; holds the per-process set-up (kinematics, renderer)."""

    def __init__(
        self, kinematics: PiperKinematics, profile: ArmProfile, config: RecordConfig | None = None
    ) -> None:
        self.kinematics = kinematics
        self.profile = profile
        self.config = config or RecordConfig()
        self.renderer = Renderer(kinematics)
        self.expert = ScriptedExpert(kinematics, self.config.expert)

    def observe(self, scene: Scene, step: int) -> npt.NDArray[np.uint8]:
        """(cameras, 3, S, S): the policy's views of the scene now."""
        policy = self.config.policy_config()
        tp = scene.third_person.camera(step)
        wrist = wrist_camera(scene, self.kinematics.flange_pose(scene.world.arm.q))
        views = []
        for name, camera in zip(CAMERAS, (tp, wrist), strict=True):
            k = camera.intrinsics
            transform = policy.image_transform(k.width, k.height, name)
            frame = render_policy_view(self.renderer, scene.world, camera, transform)
            views.append(frame.rgb.transpose(2, 0, 1))
        return np.stack(views)

    def ground_truth_cue(
        self, scene: Scene, bag: str
    ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float32]]:
        """The cued bag's mask in the full-resolution first frame (oracle) and its cue."""
        camera = scene.third_person.camera(0)
        frame = self.renderer.render(scene.world, camera, with_ids=True)
        mask = frame.object_mask(bag)
        if not mask.any():
            raise PlanError(f"{bag} is not visible in the first frame")
        k = camera.intrinsics
        transform = self.config.policy_config().image_transform(k.width, k.height)
        cue = make_cue(transform, mask, self.config.cue).astype(np.float32)
        return mask, cue

    def record(
        self,
        scene: Scene,
        *,
        instruction: str,
        deploy_instruction: str,
        go_to: str | None = None,
        paraphrases: tuple[str, ...] = (),
        meta: dict[str, object] | None = None,
    ) -> Demonstration:
        """One episode with the expert going to ``go_to`` (default: the scene's target); the cue
        marks that bag and the judge counts its delivery as success. Raises ``PlanError`` when
        the expert has no plan (nothing is recorded)."""
        bag = go_to or scene.target
        mask, cue = self.ground_truth_cue(scene, bag)
        world = SimWorld(scene, self.kinematics, self.profile, target=bag, rules=self.config.rules)
        plan = self.expert.reset(scene.world, bag)
        images, states, actions = [], [], []
        noise = _JointNoise(self.config, scene.seed)
        for _ in range(self.config.max_steps):
            position = world.arm_position
            images.append(self.observe(scene, world.step_index))
            states.append(position)
            target = self.expert.act(position)
            actions.append(target)
            free_move = self.expert.phase in _NOISY_PHASES and not self.expert.holding
            if world.step(target + noise.next(free_move)).done:
                break
        info = dict(meta or {})
        info.update(go_to=bag, named_target=scene.target, pitch_deg=plan.pitch_deg)
        info["events"] = list(world.judge.events)
        return Demonstration(
            images=np.stack(images),
            state=np.asarray(states, dtype=np.float32),
            action=np.asarray(actions, dtype=np.float32),
            target_mask=mask,
            cue=cue,
            instruction=instruction,
            deploy_instruction=deploy_instruction,
            outcome=world.outcome,
            meta=info,
            paraphrases=paraphrases,
        )


_NOISY_PHASES = (Phase.REACH, Phase.CARRY)


class _JointNoise:
    """The executed-action offset of corrective demonstrations: AR(1) per joint, gripper none."""

    def __init__(self, config: RecordConfig, scene_seed: int) -> None:
        self.std = config.action_noise_rad
        self.rho = config.action_noise_correlation
        self.rng = np.random.default_rng([config.noise_seed, scene_seed, 31])
        self.value = np.zeros(7)

    def next(self, active: bool) -> npt.NDArray[np.float64]:
        if self.std <= 0:
            return self.value
        if active:
            innovation = self.rng.normal(0.0, self.std * np.sqrt(1 - self.rho**2), 6)
            self.value[:6] = self.rho * self.value[:6] + innovation
        else:
            self.value[:6] *= 0.5  # fade out: the expert waits for the arm to settle
        return self.value
