"""Flow matching in the runtime's convention (docs/design.md, "Time convention"; openpi's rule).

``x_tau = tau * eps + (1 - tau) * a``: pure noise at tau = 1, the action chunk at tau = 0. The
velocity ``dx/dtau = eps - a`` is the regression target, so an Euler step with dtau = -1/N moves
toward the actions. Training time ``tau = 0.001 + 0.999 * Beta(1.5, 1)``: density rising toward
the noise end (mean 0.6), the high-noise steps being the ones that decide the chunk's mode.

Training-time real-time chunking (Black, Ren, Equi and Levine 2025): a delay ``d`` is drawn per
sample from the deployment's delay distribution, the first ``d`` positions of the chunk are the
clean actions (``tau = 0`` there: :func:`prefix_flow_times`), and the loss is taken on the other
positions only. At inference the committed leftover is that prefix, so no guidance is needed.
"""

from __future__ import annotations

import math

import torch

from cueflow_rt.policy.errors import FlowTimeConfigError, PrefixDriftError

TAU_ALPHA = 1.5
TAU_BETA = 1.0
TAU_MIN = 0.001
# The low-noise end that ``low_share`` adds samples to: the last two of ten Euler steps, where
# the chunk's final centimetres are set and Beta(1.5, 1) puts 9 % of its mass.
LOW_TAU_MAX = 0.2
# Rows over which a drifted prefix's offset fades back to the demonstration.
PREFIX_FADE_ROWS = 4


def sample_training_tau(
    batch: int,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    low_share: float = 0.0,
) -> torch.Tensor:
    """(batch,) flow times for training, in the runtime convention (1 = noise).

    Drawn by inverting the Beta(1.5, 1) CDF F(u) = u**1.5 from a seeded uniform, so a
    ``torch.Generator`` makes it reproducible (``torch.distributions.Beta`` takes none). With
    ``low_share`` > 0 that share of the samples is drawn uniformly from [TAU_MIN, LOW_TAU_MAX]
    instead; at 0 no further draws are taken, so the sequence is the plain one."""
    if TAU_BETA != 1.0:
        raise NotImplementedError("inverse-CDF sampling is exact only for Beta(alpha, 1)")
    check_low_tau_share(low_share)
    u = torch.rand(batch, generator=generator, device=device)
    beta_draw = u ** (1.0 / TAU_ALPHA)
    tau = TAU_MIN + (1.0 - TAU_MIN) * beta_draw
    if low_share == 0.0:
        return tau
    pick = torch.rand(batch, generator=generator, device=device) < low_share
    low = TAU_MIN + (LOW_TAU_MAX - TAU_MIN) * torch.rand(batch, generator=generator, device=device)
    return torch.where(pick, low, tau)


def check_low_tau_share(share: float) -> None:
    """FlowTimeConfigError unless the low-noise share is a probability."""
    if not (math.isfinite(share) and 0.0 <= share <= 1.0):
        raise FlowTimeConfigError(f"the low-noise share must be in [0, 1], got {share}")


def noisy_actions(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau for actions (B, H, D), noise like it, tau (B,) or per position (B, H)."""
    t = tau[:, None, None] if tau.dim() == 1 else tau[:, :, None]
    return t * noise + (1.0 - t) * actions


def sample_prefix_delays(
    batch: int,
    weights: tuple[float, ...],
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """(batch,) int64 delays ``d`` drawn with probabilities proportional to ``weights[d]``
    (inverse CDF of a seeded uniform, as :func:`sample_training_tau`)."""
    w = torch.tensor(weights, dtype=torch.float64, device=device)
    cdf = torch.cumsum(w, 0) / w.sum()
    u = torch.rand(batch, generator=generator, device=device, dtype=torch.float64)
    return torch.searchsorted(cdf, u, right=True).clamp(max=len(weights) - 1)


def committed_positions(delays: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, H) bool: position ``i`` of sample ``b`` is in its committed prefix (``i < d_b``)."""
    return torch.arange(horizon, device=delays.device)[None, :] < delays[:, None]


def check_prefix_drift(drift: float) -> None:
    """PrefixDriftError unless the prefix drift is a finite number >= 0."""
    if not (math.isfinite(drift) and drift >= 0):
        raise PrefixDriftError(f"the prefix drift must be finite and >= 0, got {drift}")


def drifted_prefix_offsets(
    delays: torch.Tensor,
    horizon: int,
    action_dim: int,
    drift: float,
    generator: torch.Generator | None = None,
    joints: int = 6,
    fade_rows: int = PREFIX_FADE_ROWS,
) -> torch.Tensor:
    """(B, H, D) offsets that turn a clean committed prefix into an old plan that drifted off.

    Per sample a per-step drift ``v`` (normalized units, std ``drift``, joints only: the gripper
    column stays 0) is drawn. The prefix row ``i < d`` is off by ``v (i + 1)``; the free rows
    start off by ``v d`` and fade back to the demonstration over ``fade_rows`` rows. At
    deployment the prefix is the robot's own earlier plan, never the expert's: with clean
    prefixes alone a base can continue the prefix and ignore the cameras."""
    check_prefix_drift(drift)
    b = delays.shape[0]
    velocity = torch.zeros(b, 1, action_dim, device=delays.device)
    draw = torch.randn(b, 1, joints, generator=generator, device=delays.device)
    velocity[:, :, :joints] = drift * draw
    rows = torch.arange(horizon, device=delays.device, dtype=velocity.dtype)[None, :]
    d = delays[:, None].to(velocity.dtype)
    fade = (1.0 - (rows - d + 1.0) / fade_rows).clamp(min=0.0)
    scale = torch.where(rows < d, rows + 1.0, d * fade)
    return scale[:, :, None] * velocity


def prefix_flow_times(tau: torch.Tensor, committed: torch.Tensor) -> torch.Tensor:
    """(B, H) per-position flow times: ``tau`` (B,) everywhere but 0 on the committed prefix."""
    return tau[:, None].expand(committed.shape).masked_fill(committed, 0.0)


def sample_committed_prefix(
    tau: torch.Tensor,
    weights: tuple[float, ...],
    horizon: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One training sample of the trained real-time mode, for each of ``tau``'s (B,) rows: the
    delays ``d`` drawn from ``weights`` (B,), the committed positions (B, H) and the per-position
    flow times (B, H), 0 on the prefix. Base and adapter training both draw their prefixes here."""
    delays = sample_prefix_delays(tau.shape[0], weights, generator, tau.device)
    committed = committed_positions(delays, horizon)
    return delays, committed, prefix_flow_times(tau, committed)


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """dx_tau / dtau = eps - a."""
    return noise - actions
