"""Sampling loops for a ``FlowPolicy``, with or without modulation.

Two integrators compute the same chunk: the Rust one (``cueflow_rt.integrate.sample_chunk``; the
CPU path) and :func:`integrate_torch`, the same arithmetic in torch for tensors on a GPU. Both
do, for k = 0..N-1 with ``tau_k = 1 - k/N`` and ``dtau = float32(-1/N)``:

``A += dtau * (v * (1 + s*gamma) + s*beta)``,  ``s = strength[b] * step_weight[k] * mask[b, h]``

and ``A += dtau * v`` when the field gives no modulation. ``1 + 0*...`` and ``+ 0`` are exact in
IEEE arithmetic, so a zero modulation reproduces unsteered sampling bit for bit in either one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import torch

from cueflow_rt.integrate import F32Array, sample_chunk
from cueflow_rt.policy.protocol import FlowPolicy

Integrator = Literal["rust", "torch"]
TorchField = Callable[
    [torch.Tensor, float], tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]
]
"""``field(chunk, tau) -> (velocity, gamma | None, beta | None)``, tensors on the chunk's device."""


def flow_times(num_steps: int) -> list[float]:
    """tau_k = 1 - k/N, from integers (the integrator's own values: no drift)."""
    return [1.0 - k / num_steps for k in range(num_steps)]


def integrate_torch(
    noise: torch.Tensor,
    num_steps: int,
    field: TorchField,
    *,
    mask: torch.Tensor | None = None,
    strength: float | torch.Tensor | None = None,
    step_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The Rust integrator's loop in torch; ``noise`` (B, H, D) is left unchanged.

    mask (H,) or (B, H), strength float or (B,), step_weights (N,): as ``sample_chunk``."""
    if num_steps < 1:
        raise ValueError("num_steps must be >= 1")
    a = noise.to(torch.float32).clone()
    b, h, _ = a.shape
    dtau = torch.tensor(np.float32(-1.0 / num_steps), device=a.device)
    strength_b = per_chunk_strength(b, a.device, strength)
    mask_bh = per_position_mask(b, h, a.device, mask)
    unit_strength = strength is None or (isinstance(strength, float) and strength == 1.0)
    unit_scale = mask is None and step_weights is None and unit_strength
    for k, tau in enumerate(flow_times(num_steps)):
        v, gamma, beta = field(a, tau)
        if gamma is None and beta is None:
            a = a + dtau * v
            continue
        g = torch.zeros_like(v) if gamma is None else _per_position(gamma)
        bt = torch.zeros_like(v) if beta is None else _per_position(beta)
        if unit_scale:  # s == 1 everywhere: 1 * x == x, so skipping it changes no bit
            a = a + dtau * (v * (1.0 + g) + bt)
            continue
        # s = strength * step_weight * mask, in the Rust kernel's order (x * 1 == x exactly).
        weight = 1.0 if step_weights is None else step_weights[k].to(torch.float32)
        s = ((strength_b * weight)[:, None] * mask_bh)[:, :, None]
        a = a + dtau * (v * (1.0 + s * g) + s * bt)
    return a


def per_chunk_strength(
    b: int, device: torch.device, strength: float | torch.Tensor | None
) -> torch.Tensor:
    if strength is None:
        return torch.ones(b, device=device)
    if isinstance(strength, float):
        return torch.full((b,), strength, device=device, dtype=torch.float32)
    return strength.to(device=device, dtype=torch.float32).expand(b)


def per_position_mask(
    b: int, h: int, device: torch.device, mask: torch.Tensor | None
) -> torch.Tensor:
    if mask is None:
        return torch.ones(b, h, device=device)
    return mask.to(device=device, dtype=torch.float32).expand(b, h)


def _per_position(x: torch.Tensor) -> torch.Tensor:
    """(B, D) broadcasts over the horizon; (B, H, D) is per position."""
    return x[:, None, :] if x.dim() == 2 else x


def sample_actions(
    policy: FlowPolicy[Any],
    prefix: object,
    noise: torch.Tensor,
    num_steps: int | None = None,
    integrator: Integrator = "rust",
) -> torch.Tensor:
    """Unsteered sampling: (B, H, D) normalized actions from noise (B, H, D)."""
    n = num_steps or policy.spec.num_steps
    with torch.no_grad():
        if integrator == "torch":

            def torch_field(x: torch.Tensor, tau: float) -> tuple[torch.Tensor, None, None]:
                t = torch.full((x.shape[0],), tau, device=x.device)
                return policy.step(prefix, x, t)[0], None, None

            return integrate_torch(noise, n, torch_field)

        def field(x: F32Array, tau: float) -> F32Array:
            t = torch.full((x.shape[0],), tau)
            # from_numpy shares x for reading only; the velocity is a fresh array.
            v, _ = policy.step(prefix, torch.from_numpy(x), t)
            return _to_f32(v)

        return torch.from_numpy(sample_chunk(noise.cpu().numpy(), n, field))


def _to_f32(x: torch.Tensor) -> F32Array:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)
