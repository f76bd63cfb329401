"""Methods as the evaluation runs them. Every one gets the same raw user instruction.

- :class:`PolicyMethod`: the built-in policy through a :class:`ChunkPredictor`. With an adapter
  it is *Ours*: System 2 grounds the instruction once from the first frame, the base gets the
  standardized (generic) prompt and the adapter the cue. Without one it is *Base*: the raw
  instruction goes to the base as its prompt.
- :class:`ExpertMethod`: the scripted expert behind the same interface, reading the simulator's
  ground truth: an oracle row, and the check that the harness itself can succeed.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.system2 import NoCue, ground_instruction
from cueflow_rt.grounding.types import GroundingBackend
from cueflow_rt.sim.expert import ScriptedExpert
from cueflow_rt.sim.scene import Scene
from cueflow_rt.steer.predictor import ChunkPredictor


class PolicyMethod:
    def __init__(self, predictor: ChunkPredictor, backend: GroundingBackend | None = None) -> None:
        if predictor.adapter is not None and backend is None:
            raise ValueError("a steered method needs a System 2 backend to ground its cue")
        self.predictor = predictor
        self.backend = backend
        self._prompt = ""
        self._cue: npt.NDArray[np.float32] | None = None

    def begin(
        self, scene: Scene, first_frame: npt.NDArray[np.uint8], instruction: str
    ) -> str | None:
        self.predictor.reset()
        if self.predictor.adapter is None or self.backend is None:
            self._prompt, self._cue = instruction, None
            return None
        config = self.predictor.base.config
        transform = config.image_transform(first_frame.shape[1], first_frame.shape[0])
        result = ground_instruction(first_frame, instruction, self.backend, transform)
        if isinstance(result, NoCue):
            return f"{result.kind.value}: {result.reason}"
        self._prompt, self._cue = result.prompt, np.asarray(result.cue, dtype=np.float32)
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        return self.predictor.predict(images, state, self._prompt, self._cue)


class ExpertMethod:
    """The expert's next targets as a chunk (it re-plans nothing; it reads the ground truth)."""

    def __init__(self, expert: ScriptedExpert, horizon: int = 16) -> None:
        self.expert = expert
        self.horizon = horizon

    def begin(
        self, scene: Scene, first_frame: npt.NDArray[np.uint8], instruction: str
    ) -> str | None:
        self.expert.reset(scene.world, scene.target)
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        # One target per call, held over the chunk: run it with execution_horizon=1.
        target = self.expert.act(state.astype(np.float64)).astype(np.float32)
        return np.repeat(target[None, :], self.horizon, axis=0)
