"""Steered sampling: the frozen policy's flow, modulated at every Euler step by the adapter.

Per chunk: the policy's prefix and the adapter's cue context, once each (the context is kept
while the cue does not change, as through an episode grounded once). Per step: the policy's
velocity and feature, then gamma and beta from the feature, the residual cue and tau; the
integrator applies ``A += dtau * (v * (1 + s*gamma) + s*beta)`` with the per-chunk strength and
per-step weights of :class:`SteerOptions`.

``integrator="rust"`` (the CPU path) goes through ``cueflow_rt.integrate.sample_chunk``: the
field reads the integrator's chunk through ``torch.from_numpy`` (no copy, never written, not
kept past the call) and returns fresh float32 arrays. ``integrator="torch"`` runs the same
arithmetic as a torch loop on the tensors' device (CUDA).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from cueflow_rt.integrate import F32Array, sample_chunk
from cueflow_rt.policy.model import PrefixCache
from cueflow_rt.policy.protocol import FlowPolicy, Observation
from cueflow_rt.policy.sampling import Integrator, flow_times, integrate_torch, per_chunk_strength
from cueflow_rt.steer.adapter import CueAdapter, CueContext
from cueflow_rt.steer.rtc import (
    CommittedPrefix,
    RtcInputs,
    frozen_modulation_mask,
    guidance_weight,
    prefix_weights,
)

# (prefix, x (B, H, D), tau) -> (velocity, feature): the policy's step as the loop calls it.
StepFn = Callable[[object, torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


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
        self._context_key: object = None
        self._context: CueContext | None = None
        self._prefix_broadcasts: bool | None = None  # None: not yet known

    def sample(
        self,
        obs: Observation,
        cue: torch.Tensor | None,
        noise: torch.Tensor,
        num_steps: int | None = None,
        options: SteerOptions = SteerOptions(),
        rtc: RtcInputs | None = None,
        committed: CommittedPrefix | None = None,
    ) -> torch.Tensor:
        """(B, H, D) normalized actions from noise (B, H, D); with ``rtc``, inpainted onto the
        previous chunk's leftover (see :mod:`cueflow_rt.steer.rtc`); with ``committed``, the
        leftover's first rows given as the chunk's clean prefix (a policy trained with prefixes;
        no guidance)."""
        if rtc is not None and committed is not None:
            raise ValueError("guided (rtc) and committed-prefix sampling are two modes; pick one")
        n = num_steps or self.policy.spec.num_steps
        draws = noise.shape[0]
        with torch.no_grad():
            prefix = self._prefix_for(obs, draws)
            context = None
            if self.adapter is not None:
                if cue is None:
                    raise ValueError("a steered sampler needs a cue (use the zero cue for none)")
                if cue.shape[0] == 1 and draws > 1:
                    cue = cue.expand(draws, *cue.shape[1:])
                context = self._context_for(self.adapter, cue, n)
            if rtc is not None:
                return self._sample_guided(prefix, context, noise, n, options, rtc)
            step: StepFn = self._plain_step
            if committed is not None:
                noise, options, step = self._committed(noise, options, committed)
            if self.integrator == "torch":
                return self._sample_torch(prefix, context, noise, n, options, step)
            return self._sample_rust(prefix, context, noise, n, options, step)

    def _prefix_for(self, obs: Observation, draws: int) -> object:
        """The prefix for ``draws`` rows of noise. A batch-of-one observation is encoded once and
        shared when the policy's prefix broadcasts (a ``PrefixCache``); otherwise it is encoded
        as ``draws`` repeated rows (what the first chunk finds out is remembered)."""
        if obs.batch_size == draws:
            return self.policy.encode_prefix(obs)
        if obs.batch_size != 1:
            raise ValueError(f"{obs.batch_size} observations for {draws} rows of noise")
        if self._prefix_broadcasts is not False:
            prefix = self.policy.encode_prefix(obs)
            self._prefix_broadcasts = isinstance(prefix, PrefixCache)
            if isinstance(prefix, PrefixCache):
                return prefix.broadcast(draws)
        return self.policy.encode_prefix(obs.repeat(draws))

    def _plain_step(
        self, prefix: object, x: torch.Tensor, tau: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.policy.step(prefix, x, torch.full((x.shape[0],), tau, device=x.device))

    def _committed(
        self, noise: torch.Tensor, options: SteerOptions, committed: CommittedPrefix
    ) -> tuple[torch.Tensor, SteerOptions, StepFn]:
        """Start, mask and step for a committed prefix: the first d rows start at the leftover,
        see flow time 0, get zero velocity (so Euler leaves them exactly as they are) and no
        modulation (the mask is 0 there)."""
        b, h, _ = noise.shape
        d = committed.delay_steps
        start = noise.clone()
        start[:, :d] = committed.actions[:, :d].to(device=noise.device, dtype=noise.dtype)
        mask = frozen_modulation_mask(b, h, d, options.mask, noise.device)
        frozen = torch.arange(h, device=noise.device) < d

        def step(prefix: object, x: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
            t = torch.full((x.shape[0], h), tau, device=x.device).masked_fill(frozen, 0.0)
            v, feature = self.policy.step(prefix, x, t)
            return v.masked_fill(frozen[None, :, None], 0.0), feature

        return start, replace(options, mask=mask), step

    def _context_for(self, adapter: CueAdapter, cue: torch.Tensor, n: int) -> CueContext:
        """The cue context, reused while the cue, N and the adapter's weights stay the same: the
        runtime grounds once per episode, so every chunk after the first skips ``prepare``."""
        key = (
            tuple(cue.shape),
            cue.dtype,
            str(cue.device),
            cue.detach().cpu().numpy().tobytes(),
            n,
            adapter.weights_version(),
        )
        if self._context is None or key != self._context_key:
            self._context = adapter.prepare(cue, flow_times(n))
            self._context_key = key
        return self._context

    def _sample_torch(
        self,
        prefix: object,
        context: CueContext | None,
        noise: torch.Tensor,
        n: int,
        options: SteerOptions,
        step: StepFn,
    ) -> torch.Tensor:
        adapter = self.adapter

        def field(
            x: torch.Tensor, tau: float
        ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
            v, feature = step(prefix, x, tau)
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
        step: StepFn,
    ) -> torch.Tensor:
        adapter = self.adapter

        def field(x: F32Array, tau: float) -> F32Array | tuple[F32Array, F32Array, F32Array]:
            v, feature = step(prefix, torch.from_numpy(x), tau)
            if adapter is None or context is None:
                return _f32(v)
            gamma, beta = adapter.modulation(context, feature, tau)
            return _f32(v), _f32(gamma), _f32(beta)  # split views: copied contiguous here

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

    def _sample_guided(
        self,
        prefix: object,
        context: CueContext | None,
        noise: torch.Tensor,
        n: int,
        options: SteerOptions,
        rtc: RtcInputs,
    ) -> torch.Tensor:
        """Steer, then guide: the field returns the guided velocity, integrated as plain Euler
        (the modulation is already inside it), through either integrator."""
        b, h, _ = noise.shape
        device = noise.device
        scale_mask = frozen_modulation_mask(b, h, rtc.delay_steps, options.mask, device)
        strength = per_chunk_strength(b, device, options.strength)
        weights = prefix_weights(h, rtc.delay_steps, rtc.execution_horizon).to(device)[
            None, :, None
        ]
        target = rtc.leftover.to(device=device, dtype=torch.float32)

        def guided(x: torch.Tensor, tau: float) -> torch.Tensor:
            k = round((1.0 - tau) * n)
            step_weight = 1.0 if options.step_weights is None else float(options.step_weights[k])
            with torch.enable_grad():
                x = x.detach().requires_grad_(True)
                t = torch.full((b,), tau, device=device)
                v, feature = self.policy.step(prefix, x, t)
                if self.adapter is not None and context is not None:
                    gamma, beta = self.adapter.modulation(context, feature, tau)
                    if gamma.dim() == 2:
                        gamma, beta = gamma[:, None, :], beta[:, None, :]
                    s = (strength * step_weight)[:, None, None] * scale_mask[:, :, None]
                    v = v * (1.0 + s * gamma) + s * beta
                predicted = x - tau * v  # the clean chunk one Euler step from here
                error = (target - predicted) * weights
                (correction,) = torch.autograd.grad(predicted, x, grad_outputs=error)
            return (v - guidance_weight(tau, rtc.max_guidance) * correction).detach()

        if self.integrator == "torch":
            return integrate_torch(noise, n, lambda x, tau: (guided(x, tau), None, None))
        chunk = sample_chunk(
            noise.cpu().numpy(), n, lambda x, tau: _f32(guided(torch.from_numpy(x), tau))
        )
        return torch.from_numpy(chunk)


def _f32(x: torch.Tensor) -> F32Array:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)
