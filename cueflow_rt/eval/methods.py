"""Methods as the evaluation runs them. Every one gets the same raw user instruction.

- :class:`PolicyMethod`: the built-in policy through a :class:`ChunkPredictor`. With an adapter
  it is *Ours*: System 2 grounds the instruction once from the first frame, the base gets the
  standardized (generic) prompt and the adapter the cue. Without one it is *Base* (or *Base-L*,
  the same class on a base fine-tuned with paraphrased prompts): the raw instruction goes to the
  base as its prompt. With ``oracle=True`` the cue comes from the simulator's ground truth (the
  renderer's id buffer) instead of pixels: only ever in a row labelled "(oracle)". Its
  steering strength per chunk comes from a :class:`~cueflow_rt.eval.phase.StrengthRule`:
  constant 1.0 by default (the results before phase strength existed), or from the rollout's
  phase (``strength="phase"`` in a spec; joint state and nominal calibration only).
- :class:`ExpertMethod`: the scripted expert behind the same interface, reading the simulator's
  ground truth: an oracle row, and the check that the harness itself can succeed.
- ``cueflow_rt.baselines``: :class:`GeometricMethod` (MOKA-like) and
  :class:`VisualPromptMethod` (VP-VLA-style).

:class:`MethodSpec` is a method as plain data (a label, a kind, checkpoint paths): what the
command line builds and worker processes rebuild with :func:`build_method`. A spec whose method
reads the ground truth must carry "(oracle)" in its label; constructing one without is an error.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.baselines.geometric import GeometricMethod
from cueflow_rt.baselines.visual_prompt import VisualPromptMethod, read_style
from cueflow_rt.eval.phase import STRENGTH_NAMES, ConstantRule, StrengthRule, strength_rule
from cueflow_rt.grounding.instruction import ParseFailure, parse_instruction
from cueflow_rt.grounding.offline import OfflineBackend
from cueflow_rt.grounding.system2 import NoCue, ground_instruction
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import GroundingBackend
from cueflow_rt.noise_scale import check_chunk_samples, check_noise_scale
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.sim.expert import PlanError, ScriptedExpert
from cueflow_rt.sim.oracle import OracleBackend, bag_matches
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Scene
from cueflow_rt.steer.adapter import cue_config_for
from cueflow_rt.steer.ensemble import EnsemblePredictor
from cueflow_rt.steer.predictor import ChunkPredictor, ServedView

ORACLE_TAG = "(oracle)"


class PolicyMethod:
    def __init__(
        self,
        predictor: ChunkPredictor | EnsemblePredictor,
        backend: GroundingBackend | None = None,
        *,
        oracle_renderer: Renderer | None = None,
        strength: StrengthRule | None = None,
        command_prompt: bool = False,
    ) -> None:
        steered = predictor.adapter is not None
        if command_prompt and steered:
            raise ValueError("the command prompt is for an unsteered base (Ours grounds its own)")
        if steered and backend is None and oracle_renderer is None:
            raise ValueError("a steered method needs a System 2 backend to ground its cue")
        if oracle_renderer is not None and not steered:
            raise ValueError("an oracle cue needs an adapter to take it")
        self.predictor = predictor
        self.backend = backend
        self.oracle_renderer = oracle_renderer
        self.strength: StrengthRule = strength or ConstantRule()
        # Unsteered: the raw instruction as its prompt, or (a diagnostic row) the standardized
        # command the instruction parses to, the one sentence the fine-tuning corpora speak.
        self.command_prompt = command_prompt
        self.strengths: list[float] = []  # this episode's, one per chunk (diagnostics)
        self._prompt = ""
        self._cue: npt.NDArray[np.float32] | None = None
        self._transform: PolicyImageTransform | None = None

    @property
    def reads_ground_truth(self) -> bool:
        return self.oracle_renderer is not None or bool(self.backend and self.backend.is_oracle)

    @property
    def policy_config(self) -> ServedView:
        return self.predictor.base.config

    def begin(
        self,
        scene: Scene,
        first_frame: npt.NDArray[np.uint8],
        instruction: str,
        cue_instruction: str | None = None,
    ) -> str | None:
        self.predictor.reset()
        self.strengths, self._transform = [], None
        if self.predictor.adapter is None:
            self._prompt, self._cue = instruction, None
            if self.command_prompt:
                parsed = parse_instruction(instruction)
                if isinstance(parsed, ParseFailure):
                    return f"unparsed: {parsed.reason}"
                self._prompt = parsed.command
            return None
        backend = self.backend
        if self.oracle_renderer is not None:
            frame = self.oracle_renderer.render(
                scene.world, scene.third_person.camera(0), with_ids=True
            )
            backend = OracleBackend(scene.world, frame)
        assert backend is not None
        config = self.predictor.base.config
        transform = config.image_transform(first_frame.shape[1], first_frame.shape[0])
        result = ground_instruction(
            first_frame,
            cue_instruction or instruction,
            backend,
            transform,
            cue_config_for(self.predictor.adapter),
        )
        if isinstance(result, NoCue):
            return f"{result.kind.value}: {result.reason}"
        self._transform = transform  # the phase is measured on the cue's own grid
        self._prompt, self._cue = result.prompt, np.asarray(result.cue, dtype=np.float32)
        if cue_instruction is not None:
            # Cue swap: the base is told bag A in words (the standardized command naming it),
            # the adapter is cued to bag B; the generic prompt would leave nothing to contradict.
            own = parse_instruction(instruction)
            if isinstance(own, ParseFailure):
                return f"unparsed: {own.reason}"
            self._prompt = own.command
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        strength = self._strength(state)
        return self.predictor.predict(images, state, self._prompt, self._cue, strength=strength)

    def _strength(self, state: npt.NDArray[np.float32]) -> float | None:
        """None (unsteered: the predictor ignores it) or the rule's strength for this chunk."""
        if self._cue is None or self._transform is None:
            return None
        value = float(self.strength(state, self._cue, self._transform))
        self.strengths.append(value)
        return value


class ExpertMethod:
    """The expert's next targets as a chunk (it re-plans nothing; it reads the ground truth).

    In the cue-swap test it goes to the cued bag (it is told the ground truth of the cue)."""

    uses_images = False  # scripted: plays its plan open loop
    reads_ground_truth = True

    def __init__(self, expert: ScriptedExpert, horizon: int = 16) -> None:
        self.expert = expert
        self.horizon = horizon

    def begin(
        self,
        scene: Scene,
        first_frame: npt.NDArray[np.uint8],
        instruction: str,
        cue_instruction: str | None = None,
    ) -> str | None:
        target = scene.target
        if cue_instruction is not None:
            target = _bag_named_by(scene, cue_instruction) or target
        try:
            self.expert.reset(scene.world, target)
        except PlanError as error:
            return f"no plan: {error}"
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        # One target per call, held over the chunk: run it with execution_horizon=1.
        target = self.expert.act(state.astype(np.float64)).astype(np.float32)
        return np.repeat(target[None, :], self.horizon, axis=0)


def _bag_named_by(scene: Scene, instruction: str) -> str | None:
    parsed = parse_instruction(instruction)
    if isinstance(parsed, ParseFailure):
        return None
    names = [b.name for b in scene.world.bags if bag_matches(b, parsed.target)]
    return names[0] if len(names) == 1 else None


class MethodKind(enum.Enum):
    POLICY = "policy"  # Base, Base-L (no adapter) and Ours (adapter)
    GEOMETRIC = "geometric"  # MOKA-like
    VISUAL_PROMPT = "visual_prompt"  # VP-VLA-style
    EXPERT = "expert"  # scripted, ground truth


@dataclass(frozen=True)
class MethodSpec:
    label: str
    kind: str  # a MethodKind value
    base: str | None = None
    adapter: str | None = None
    oracle_cue: bool = False  # ground-truth cue instead of System 2 (labelled rows only)
    strength: str = "constant"  # steering strength rule (eval.phase): "constant" or "phase"
    command_prompt: bool = False  # unsteered: the standardized command, not the raw instruction
    noise_scale: float = 1.0  # std of the noise a learned policy's chunk starts from
    chunk_samples: int = 1  # noise draws a learned policy's chunk averages
    flow_steps: int | None = None  # Euler steps per chunk of a learned policy; None: the base's
    # Further (base, adapter) pairs whose chunks a steered row averages with its own
    # (steer/ensemble.py); empty: the row's pair alone.
    members: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        kind = MethodKind(self.kind)
        if kind in (MethodKind.POLICY, MethodKind.VISUAL_PROMPT) and self.base is None:
            raise ValueError(f"{self.label}: a {kind.value} method needs a base checkpoint")
        if self.oracle_cue and (kind is not MethodKind.POLICY or self.adapter is None):
            raise ValueError(f"{self.label}: only a steered policy takes an oracle cue")
        if self.strength not in STRENGTH_NAMES:
            raise ValueError(f"{self.label}: unknown strength {self.strength!r}")
        if self.command_prompt and (kind is not MethodKind.POLICY or self.adapter is not None):
            raise ValueError(f"{self.label}: only an unsteered base takes the command prompt")
        check_noise_scale(self.noise_scale)
        check_chunk_samples(self.chunk_samples)
        if self.flow_steps is not None and self.flow_steps < 1:
            raise ValueError(f"{self.label}: flow steps must be at least 1, got {self.flow_steps}")
        samples_noise = (
            self.noise_scale != 1.0 or self.chunk_samples != 1 or self.flow_steps is not None
        )
        if samples_noise and kind not in (MethodKind.POLICY, MethodKind.VISUAL_PROMPT):
            raise ValueError(f"{self.label}: only a learned policy samples from noise")
        if self.members and (kind is not MethodKind.POLICY or self.adapter is None):
            raise ValueError(f"{self.label}: only a steered policy averages with other pairs")
        if self.strength != "constant" and (kind is not MethodKind.POLICY or self.adapter is None):
            raise ValueError(f"{self.label}: only a steered policy takes a strength rule")
        if self.reads_ground_truth and ORACLE_TAG not in self.label:
            raise ValueError(
                f"{self.label!r} reads the simulator's ground truth: label it {ORACLE_TAG}"
            )

    @property
    def reads_ground_truth(self) -> bool:
        return self.oracle_cue or MethodKind(self.kind) is MethodKind.EXPERT

    def execution_horizon(self, default: int) -> int:
        """Scripted methods hand back one target per call (held over the chunk): horizon 1."""
        if MethodKind(self.kind) in (MethodKind.EXPERT, MethodKind.GEOMETRIC):
            return 1
        return default


def _predictor(spec: MethodSpec, base: str, adapter: str | None = None) -> ChunkPredictor:
    """A learned row's predictor for one (base, adapter) pair, sampled as the spec says."""
    return ChunkPredictor.from_checkpoints(
        base,
        adapter,
        num_steps=spec.flow_steps,
        noise_scale=spec.noise_scale,
        samples=spec.chunk_samples,
    )


def build_method(spec: MethodSpec, renderer: Renderer | None = None) -> object:
    """The method of a spec (a ``ChunkMethod``), loading its checkpoints."""
    kind = MethodKind(spec.kind)
    if kind is MethodKind.EXPERT:
        return ExpertMethod(ScriptedExpert(PiperKinematics.from_profile("piper")))
    if kind is MethodKind.GEOMETRIC:
        # Its cue is built on the base's patch grid (only the mask matters to it).
        return GeometricMethod(
            OfflineBackend(), PiperKinematics.from_profile("piper"), policy_config=BaseConfig()
        )
    assert spec.base is not None
    if kind is MethodKind.VISUAL_PROMPT:
        style = read_style(spec.base)
        return VisualPromptMethod(_predictor(spec, spec.base), OfflineBackend(), style)
    pairs = [(spec.base, spec.adapter), *spec.members]
    members = [_predictor(spec, base, adapter) for base, adapter in pairs]
    predictor = members[0] if len(members) == 1 else EnsemblePredictor(members)
    if spec.adapter is None:
        return PolicyMethod(predictor, command_prompt=spec.command_prompt)
    strength = strength_rule(spec.strength)
    if spec.oracle_cue:
        if renderer is None:
            raise ValueError("an oracle cue needs the evaluation's renderer")
        return PolicyMethod(predictor, oracle_renderer=renderer, strength=strength)
    return PolicyMethod(predictor, OfflineBackend(), strength=strength)
