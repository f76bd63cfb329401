"""Steered sampling: the frozen policy's flow, modulated at every Euler step by the adapter.

Per chunk: the policy's prefix and the adapter's cue context, once each. Per step: the policy's
velocity and feature, then gamma and beta from the feature, the residual cue and tau; the
integrator applies ``A += dtau * (v * (1 + s*gamma) + s*beta)`` with the per-chunk strength and
per-step weights of :class:`SteerOptions`.

``integrator="rust"`` (the CPU path) goes through ``cueflow_rt.integrate.sample_chunk``: the
field reads the integrator's chunk through ``torch.from_numpy`` (no copy, never written, not
kept past the call) and returns fresh float32 arrays; the FiLM head's per-step half runs in
numpy there (``NumpyFiLMStep``). ``integrator="torch"`` runs the same
arithmetic as a torch loop on the tensors' device (CUDA).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cueflow_rt.integrate import F32Array, sample_chunk
from cueflow_rt.policy.protocol import FlowPolicy, Observation
from cueflow_rt.policy.sampling import Integrator, flow_times, integrate_torch
from cueflow_rt.steer.adapter import CueAdapter, CueContext
from cueflow_rt.steer.modules import NumpyFiLMStep


@dataclass(frozen=True, eq=False)
class SteerOptions:
    """strength: float or (B,) per chunk (set from the rollout's phase, see ``schedule``);
    step_weights: (N,) per flow step; mask: (H,) or (B, H) in [0, 1] (0 on positions frozen by
    real-time chunking)."""

    strength: float | torch.Tensor | None = None
    step_weights: torch.Tensor | None = None
    mask: torch.Tensor | None = None


class SteeredSampler:
    """A ``FlowPolicy`` plus an adapter (or none: the frozen policy alone, same loop)."""

    def __init__(
        self,
        policy: FlowPolicy[Any],
        adapter: CueAdapter | None,
        integrator: Integrator = "rust",
    ) -> None:
        self.policy = policy
        self.adapter = adapter
        self.integrator = integrator

    def sample(
        self,
        obs: Observation,
        cue: torch.Tensor | None,
        noise: torch.Tensor,
        num_steps: int | None = None,
        options: SteerOptions = SteerOptions(),
    ) -> torch.Tensor:
        """(B, H, D) normalized actions from noise (B, H, D)."""
        n = num_steps or self.policy.spec.num_steps
        with torch.no_grad():
            prefix = self.policy.encode_prefix(obs)
            context = None
            if self.adapter is not None:
                if cue is None:
                    raise ValueError("a steered sampler needs a cue (use the zero cue for none)")
                context = self.adapter.prepare(cue, flow_times(n))
            if self.integrator == "torch":
                return self._sample_torch(prefix, context, noise, n, options)
            return self._sample_rust(prefix, context, noise, n, options)

    def _sample_torch(
        self,
        prefix: object,
        context: CueContext | None,
        noise: torch.Tensor,
        n: int,
        options: SteerOptions,
    ) -> torch.Tensor:
        adapter = self.adapter

        def field(
            x: torch.Tensor, tau: float
        ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
            t = torch.full((x.shape[0],), tau, device=x.device)
            v, feature = self.policy.step(prefix, x, t)
            if adapter is None or context is None:
                return v, None, None
            gamma, beta = adapter.modulation(context, feature, tau)
            return v, gamma, beta

        return integrate_torch(
            noise,
            n,
            field,
            mask=options.mask,
            strength=options.strength,
            step_weights=options.step_weights,
        )

    def _sample_rust(
        self,
        prefix: object,
        context: CueContext | None,
        noise: torch.Tensor,
        n: int,
        options: SteerOptions,
    ) -> torch.Tensor:
        adapter = self.adapter
        # The adapter's per-step half runs in numpy here (see NumpyFiLMStep: a third of the
        # torch dispatcher's cost); the torch head remains the fallback and the reference.
        head = (
            None
            if context is None or adapter is None
            else NumpyFiLMStep(adapter.film, context.step_terms)
        )

        def field(x: F32Array, tau: float) -> F32Array | tuple[F32Array, F32Array, F32Array]:
            t = torch.full((x.shape[0],), tau)
            v, feature = self.policy.step(prefix, torch.from_numpy(x), t)
            if adapter is None or context is None or head is None:
                return _f32(v)
            modulation = head(feature.detach().cpu().numpy(), tau)
            if modulation is None:
                gamma, beta = adapter.modulation(context, feature, tau)
                return _f32(v), _f32(gamma), _f32(beta)
            return _f32(v), modulation[0], modulation[1]

        strength = options.strength
        chunk = sample_chunk(
            noise.cpu().numpy(),
            n,
            field,
            mask=None if options.mask is None else options.mask.cpu().numpy(),
            strength=strength.cpu().numpy() if isinstance(strength, torch.Tensor) else strength,
            step_weights=None
            if options.step_weights is None
            else options.step_weights.cpu().numpy(),
        )
        return torch.from_numpy(chunk)


def _f32(x: torch.Tensor) -> F32Array:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)
