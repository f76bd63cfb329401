"""Wrappers stacked on ``FlowPolicy``: time-convention conversion for outside models.

A model trained with noise at t = 0 (GR00T's flow head: t from 0 to 1, velocity ~ action -
noise) becomes a runtime policy through :class:`NoiseAtZeroPolicy`: its time is t = 1 - tau,
and its velocity dx/dt is negated to give dx/dtau. Models already in the runtime convention
(openpi, LeRobot's pi0 / pi0.5 / SmolVLA) need no conversion, only their feature hook.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Generic, Protocol, TypeVar

import torch

from cueflow_rt.policy.protocol import Observation, PolicySpec

PrefixT = TypeVar("PrefixT")


class NoiseAtZeroModel(Protocol[PrefixT]):
    """A model whose ``model_step`` takes t with noise at t = 0 and returns (dx/dt, feature)."""

    @property
    def spec(self) -> PolicySpec: ...

    def encode_prefix(self, obs: Observation) -> PrefixT: ...

    def model_step(
        self, prefix: PrefixT, x: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


class NoiseAtZeroPolicy(Generic[PrefixT]):
    """``FlowPolicy[PrefixT]`` over a noise-at-0 model."""

    def __init__(self, model: NoiseAtZeroModel[PrefixT]) -> None:
        self.model = model

    @property
    def spec(self) -> PolicySpec:
        # step() speaks the runtime's convention; the spec records the model's own.
        return replace(self.model.spec, time_convention="noise_at_0")

    def encode_prefix(self, obs: Observation) -> PrefixT:
        with torch.no_grad():
            return self.model.encode_prefix(obs)

    def step(
        self, prefix: PrefixT, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        velocity_t, feature = self.model.model_step(prefix, x, 1.0 - tau)
        return -velocity_t, feature  # dx/dtau = -dx/dt
