"""Flow matching in the runtime's convention (ref/flow_policies.md §0, openpi's training rule).

``x_tau = tau * eps + (1 - tau) * a``: pure noise at tau = 1, the action chunk at tau = 0. The
velocity ``dx/dtau = eps - a`` is the regression target, so an Euler step with dtau = -1/N moves
toward the actions. Training time ``tau = 0.001 + 0.999 * Beta(1.5, 1)``: density rising toward
the noise end (mean 0.6), the high-noise steps being the ones that decide the chunk's mode.
"""

from __future__ import annotations

import torch

TAU_ALPHA = 1.5
TAU_BETA = 1.0
TAU_MIN = 0.001


def sample_training_tau(
    batch: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """(batch,) flow times for training, in the runtime convention (1 = noise).

    Drawn by inverting the Beta(1.5, 1) CDF F(u) = u**1.5 from a seeded uniform, so a
    ``torch.Generator`` makes it reproducible (``torch.distributions.Beta`` takes none)."""
    if TAU_BETA != 1.0:
        raise NotImplementedError("inverse-CDF sampling is exact only for Beta(alpha, 1)")
    u = torch.rand(batch, generator=generator, device=device)
    beta_draw = u ** (1.0 / TAU_ALPHA)
    return TAU_MIN + (1.0 - TAU_MIN) * beta_draw


def noisy_actions(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau for actions (B, H, D), noise like it, tau (B,)."""
    t = tau[:, None, None]
    return t * noise + (1.0 - t) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """dx_tau / dtau = eps - a."""
    return noise - actions
