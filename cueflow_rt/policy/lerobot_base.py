"""A LeRobot flow policy as a served base: what ``ChunkPredictor`` (serving, evaluation, the
demo) needs beside the ``FlowPolicy`` itself.

:class:`LeRobotView` answers what the built-in base's ``BaseConfig`` answers for the runtime:
the cameras and the square view they are letterboxed to (the side of the policy's camera
features), the cue's patch grid on that view (the adapter's, which was trained on it), the
state and real action dims, the chunk and execution horizons, the flow steps. The images the
predictor takes are that view; the wrapper's ``InputConverter`` then resizes them to the model's
resolution as LeRobot does.

:class:`LeRobotBase` is the wrapped policy with its tokenizer and that view; it is an
``nn.Module`` holding the frozen model, so device and eval mode work as for the built-in base.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from cueflow_rt.policy.errors import CameraKeyError, PolicyInputError
from cueflow_rt.policy.lerobot_flow import (
    LeRobotFlowPolicy,
    LeRobotPrefix,
    LoadedLeRobot,
    TextTokenizer,
    load_lerobot_policy,
)
from cueflow_rt.policy.protocol import Observation, PolicySpec

if TYPE_CHECKING:
    from cueflow_rt.grounding.transform import PolicyImageTransform

DEFAULT_CUE_ROWS = 16  # the cue grid when no adapter says otherwise (the built-in base's)


@dataclass(frozen=True)
class LeRobotView:
    camera_keys: tuple[str, ...]
    image_size: int
    cue_patch: int
    state_dim: int
    action_dim: int  # the robot's (real) dims; the model's padded ones are in the spec
    horizon: int
    execution_horizon: int
    num_steps: int
    # A LeRobot policy is not trained with committed prefixes: real-time chunking is guided.
    rtc_prefix_delays: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.cue_patch <= 0 or self.image_size % self.cue_patch:
            raise PolicyInputError(
                f"a cue patch of {self.cue_patch} px does not tile a {self.image_size} px view"
            )

    @property
    def num_cameras(self) -> int:
        return len(self.camera_keys)

    @property
    def cue_grid(self) -> tuple[int, int]:
        n = self.image_size // self.cue_patch
        return n, n

    def image_transform(self, source_width: int, source_height: int) -> PolicyImageTransform:
        """The camera-to-view letterbox whose patch grid is the cue grid (as ``BaseConfig``'s).
        Imported here: policy/ needs OpenCV only when serving."""
        from cueflow_rt.grounding.transform import PolicyImageTransform

        return PolicyImageTransform(
            source_width, source_height, self.image_size, self.image_size, self.cue_patch
        )


def view_side(config: dict[str, Any], camera_keys: tuple[str, ...]) -> int:
    """The square side every camera feature of the policy has ([3, S, S] in config.json)."""
    features: dict[str, Any] = config.get("input_features") or {}
    shapes = {tuple(int(n) for n in features[k]["shape"]) for k in camera_keys}
    if len(shapes) != 1:
        raise CameraKeyError(f"the policy's cameras have different shapes {sorted(shapes)}")
    (shape,) = shapes
    if len(shape) != 3 or shape[1] != shape[2]:
        raise CameraKeyError(f"serving needs square [3, S, S] camera features, got {list(shape)}")
    return shape[1]


def cue_patch_for(side: int, cue_grid: tuple[int, int] | None) -> int:
    """The patch size that puts ``cue_grid`` (the adapter's) on a ``side`` px view."""
    if cue_grid is None:
        return side // DEFAULT_CUE_ROWS if side % DEFAULT_CUE_ROWS == 0 else 1
    rows, cols = cue_grid
    if rows != cols or side % rows:
        raise PolicyInputError(f"a {rows}x{cols} cue grid does not tile the {side} px view")
    return side // rows


class LeRobotBase(nn.Module):
    """``FlowPolicy[LeRobotPrefix]`` plus the served base's view, tokenizer and action maps."""

    def __init__(self, loaded: LoadedLeRobot, cue_grid: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.flow: LeRobotFlowPolicy = loaded.policy
        self.model = loaded.policy.model  # registered: parameters(), .to() and eval() reach it
        self.tokenizer: TextTokenizer = loaded.tokenizer
        self.weights = loaded.weights
        side = view_side(loaded.config, loaded.camera_keys)
        spec = loaded.policy.spec
        self.config = LeRobotView(
            camera_keys=loaded.camera_keys,
            image_size=side,
            cue_patch=cue_patch_for(side, cue_grid),
            state_dim=int(loaded.config["input_features"]["observation.state"]["shape"][0]),
            action_dim=spec.real_action_dim,
            horizon=spec.horizon,
            execution_horizon=spec.execution_horizon,
            num_steps=spec.num_steps,
        )

    def train(self, mode: bool = True) -> LeRobotBase:
        """The base stays frozen: the wrapped model is kept in eval mode whatever is asked."""
        super().train(False)
        return self

    @property
    def spec(self) -> PolicySpec:
        return self.flow.spec

    def encode_prefix(self, obs: Observation) -> LeRobotPrefix:
        return self.flow.encode_prefix(obs)

    def step(
        self, prefix: LeRobotPrefix, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.flow.step(prefix, x, tau)

    # LeRobot policies act in absolute targets (their own delta options live inside their
    # processors), so the state the built-in delta frame needs is not used here.
    def normalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.flow.normalize_actions(actions)

    def unnormalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.flow.unnormalize_actions(actions)


def load_lerobot_base(
    directory: str | Path,
    device: str | torch.device = "cpu",
    cue_grid: tuple[int, int] | None = None,
) -> LeRobotBase:
    """A LeRobot policy directory as a served base; its statistics must be saved with it (a
    served policy has no dataset to take them from)."""
    return LeRobotBase(load_lerobot_policy(directory, device), cue_grid)
