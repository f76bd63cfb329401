"""The ``FlowPolicy`` protocol: what the runtime needs from a flow-matching VLA.

The runtime owns the sampling loop (docs/design.md, "The FlowPolicy protocol"). A policy
encodes the prefix once per chunk (images, language, state; immutable, computed without grad)
and then answers one flow step at a time:

``step(prefix, x, tau) -> (velocity, feature)``

in the runtime's time convention: noise at ``tau = 1``, actions at ``tau = 0``, and velocity
``dx/dtau``, so that Euler with ``dtau = -1/N`` takes noise to actions. ``feature`` is the
action-expert hidden state that feeds the action output projection (B, H, F), float32: the
adapter's input. A wrapper around a model with another convention (GR00T: noise at 0) converts
time and velocity sign here, so nothing downstream knows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, TypeVar, runtime_checkable

import torch

TimeConvention = Literal["noise_at_1", "noise_at_0"]


@dataclass(frozen=True)
class PolicySpec:
    """What a policy declares about its actions (the server repeats it to the bridge)."""

    horizon: int  # H, actions per chunk
    action_dim: int  # D, as the model emits it (padded dims included)
    real_action_dim: int  # the robot's dims (6 joints + gripper = 7)
    feature_dim: int  # F, width of the action-expert feature
    num_steps: int  # default N
    execution_horizon: int  # s, actions executed from a chunk before the next one replaces it
    time_convention: TimeConvention = "noise_at_1"  # of the model; step() always speaks noise_at_1
    action_rate_hz: float = 15.0


@dataclass(frozen=True)
class Observation:
    """A batch of observations, already on the policy's device.

    ``images`` (B, cameras, 3, S, S) uint8 in the policy's view (the transform that places the
    cue on the patch grid); ``state`` (B, state_dim) raw units; ``tokens``/``token_mask``
    (B, L) from the policy's tokenizer; ``visual_keep`` (B, visual tokens) bool or None: image
    tokens to keep (adapter training masks some while the cue stays whole); ``state_keep`` (B,)
    bool or None: whether each row's state token is attended to (base training drops some,
    ``policy/state_noise.py``; serving never does).
    """

    images: torch.Tensor
    state: torch.Tensor
    tokens: torch.Tensor
    token_mask: torch.Tensor
    visual_keep: torch.Tensor | None = None
    state_keep: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    def repeat(self, batch: int) -> Observation:
        """A batch-of-one observation as ``batch`` identical rows."""
        if self.batch_size != 1:
            raise ValueError(
                f"only a batch-of-one observation repeats, this one has {self.batch_size}"
            )
        keep = None if self.visual_keep is None else self.visual_keep.repeat(batch, 1)
        state_keep = None if self.state_keep is None else self.state_keep.repeat(batch)
        return Observation(
            self.images.repeat(batch, *([1] * (self.images.dim() - 1))),
            self.state.repeat(batch, 1),
            self.tokens.repeat(batch, 1),
            self.token_mask.repeat(batch, 1),
            keep,
            state_keep,
        )

    def to(self, device: torch.device | str) -> Observation:
        keep = None if self.visual_keep is None else self.visual_keep.to(device)
        state_keep = None if self.state_keep is None else self.state_keep.to(device)
        return Observation(
            self.images.to(device),
            self.state.to(device),
            self.tokens.to(device),
            self.token_mask.to(device),
            keep,
            state_keep,
        )


PrefixT = TypeVar("PrefixT")


@runtime_checkable
class FlowPolicy(Protocol[PrefixT]):
    """A frozen flow-matching policy, stepped by the runtime. ``PrefixT`` is opaque to callers."""

    @property
    def spec(self) -> PolicySpec: ...

    def encode_prefix(self, obs: Observation) -> PrefixT:
        """Once per chunk, under no_grad. The result is never modified by ``step``."""
        ...

    def step(
        self, prefix: PrefixT, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, H, D) float32, tau (B,) or (B, H) in the runtime convention ->
        (velocity dx/dtau (B, H, D), feature (B, H, F)). Must not keep or write ``x``."""
        ...
