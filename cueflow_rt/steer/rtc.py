"""Real-time chunking (Black, Galliker and Levine 2025) composed with cue steering.

While a chunk is computed the robot keeps executing the previous one, so the first ``d`` actions
of the new chunk (``d`` = the inference delay in action steps, counted from steps actually
consumed) are already fixed: they must equal what the robot is doing. RTC inpaints the new chunk
onto the previous one's leftover with training-free guidance (Pi-GDM): at each flow step the
predicted clean chunk ``x0 = x - tau * v`` is pulled toward the leftover ``Y`` through a
vector-Jacobian product of the network, weighted by a soft mask ``W`` (1 on the frozen steps,
an exponential ramp over the overlap, 0 on the steps the new chunk alone decides).

Composition with steering (docs/design.md, "Steering and real-time chunking"): steer first,
then guide — ``v~ = v * (1 + s*gamma) + s*beta`` with ``s = 0`` on the frozen steps (the cue
must not pull actions the robot has already executed), ``x0 = x - tau * v~``, and the guided
velocity ``v~ - w * VJP``. Leftovers are padded with the last real action, never zeros (a zero in
normalized space decodes to the dataset mean).

Runtime convention: noise at tau = 1, so the paper's time is ``t = 1 - tau`` and its velocity
is ``-v``; the guidance weight is ``min(max_guidance, tau / ((1 - tau) * r2))`` with
``r2 = tau^2 / ((1 - tau)^2 + tau^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from cueflow_rt.policy.sampling import per_position_mask


@dataclass(frozen=True, eq=False)
class RtcInputs:
    """What the runtime knows when it asks for a chunk."""

    leftover: torch.Tensor  # (B, H, D) normalized: the previous chunk's plan for these steps
    delay_steps: int  # d: steps that will have run from the old chunk when this one arrives
    execution_horizon: int  # s: steps of each chunk the robot executes before the next arrives
    max_guidance: float = 5.0  # the paper's beta clip (Kinetix 5; LeRobot 10)

    def __post_init__(self) -> None:
        h = self.leftover.shape[1]
        if not 0 <= self.delay_steps <= self.execution_horizon <= h - self.delay_steps:
            raise ValueError(
                f"RTC needs d <= s <= H - d; got d={self.delay_steps}, "
                f"s={self.execution_horizon}, H={h}"
            )
        if not (self.max_guidance >= 0 and math.isfinite(self.max_guidance)):
            raise ValueError("max_guidance must be finite and >= 0")


@dataclass(frozen=True, eq=False)
class CommittedPrefix:
    """Training-time real-time chunking (Black, Ren, Equi and Levine 2025) at inference: the first
    ``d`` rows of the chunk are the robot's committed leftover, given to a policy trained with
    clean prefixes as clean actions (flow time 0 there), never integrated and never modulated.
    No guidance is computed: a chunk costs what plain sampling costs."""

    actions: torch.Tensor  # (B, H, D) normalized: the leftover, padded with its last real action
    delay_steps: int  # d: rows committed (0: plain sampling)

    def __post_init__(self) -> None:
        h = self.actions.shape[1]
        if not 0 <= self.delay_steps < h:
            raise ValueError(
                f"a committed prefix needs 0 <= d < H; got d={self.delay_steps}, H={h}"
            )


def prefix_weights(horizon: int, delay: int, execution_horizon: int) -> torch.Tensor:
    """The soft mask W (H,): 1 for i < d; ``c (e^c - 1) / (e - 1)`` with
    ``c = (H - s - i) / (H - s - d + 1)`` for d <= i < H - s; 0 for i >= H - s."""
    i = torch.arange(horizon, dtype=torch.float64)
    overlap_end = horizon - execution_horizon
    c = (overlap_end - i) / (overlap_end - delay + 1)
    ramp = c * torch.expm1(c) / math.expm1(1.0)
    w = torch.where(i < delay, torch.ones_like(i), torch.where(i < overlap_end, ramp, 0.0))
    return w.to(torch.float32)


def pad_leftover(real: np.ndarray, horizon: int) -> np.ndarray:
    """The leftover (n, D) of the previous chunk padded to (H, D) with its last real action."""
    if real.ndim != 2 or real.shape[0] == 0:
        raise ValueError("the leftover needs at least one real action, shape (n, D)")
    if real.shape[0] >= horizon:
        return np.ascontiguousarray(real[:horizon])
    pad = np.repeat(real[-1:], horizon - real.shape[0], axis=0)
    return np.concatenate([real, pad], axis=0)


def guidance_weight(tau: float, max_guidance: float) -> float:
    """``min(beta, (1 - t) / (t * r2))`` in the runtime's time (t = 1 - tau)."""
    t = 1.0 - tau
    if t <= 0.0:  # pure noise: the bound is infinite, so the clip decides
        return max_guidance
    r2 = (1.0 - t) ** 2 / (t**2 + (1.0 - t) ** 2)
    if r2 == 0.0:
        return max_guidance
    return min(max_guidance, (1.0 - t) / (t * r2))


def frozen_modulation_mask(
    batch: int, horizon: int, delay: int, mask: torch.Tensor | None, device: torch.device
) -> torch.Tensor:
    """(B, H): the caller's steering mask with the d frozen steps set to 0."""
    out = per_position_mask(batch, horizon, device, mask).clone()
    out[:, :delay] = 0.0
    return out
