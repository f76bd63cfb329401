"""The adapter's parts (paper §3.3): cue encoder E, projection heads P_c, P_a, P_delta, and the
FiLM head that predicts gamma and beta at every flow step."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from cueflow_rt.policy.layers import sincos_embedding
from cueflow_rt.steer.config import AdapterConfig


class CueEncoder(nn.Module):
    """E: heatmap (B, rows, cols) -> (B, cue_dim).

    An MLP over the whole grid (each patch has its own input weights, so the encoding is
    position-aware by construction) plus Fourier features of the heatmap's soft centroid, which
    vary smoothly with the target's position and so carry over to positions the demonstrations
    never cued. The spatial-contrastive loss asks exactly for this: tell a cue from its shifted
    copies. A conv stem did the same job at three times the per-chunk cost on one CPU thread."""

    coords: torch.Tensor
    frequencies: torch.Tensor

    def __init__(self, config: AdapterConfig) -> None:
        super().__init__()
        rows, cols = config.cue_grid
        yy, xx = torch.meshgrid(
            torch.linspace(-1, 1, rows), torch.linspace(-1, 1, cols), indexing="ij"
        )
        self.register_buffer(
            "coords", torch.stack([yy.flatten(), xx.flatten()], 1), persistent=False
        )
        self.register_buffer(
            "frequencies", math.pi * 2.0 ** torch.arange(config.cue_frequencies), persistent=False
        )
        fourier = 2 * 2 * config.cue_frequencies
        self.hidden = nn.Linear(rows * cols + fourier + 1, config.cue_hidden)
        self.out = nn.Linear(config.cue_hidden, config.cue_dim)

    def forward(self, cue: torch.Tensor) -> torch.Tensor:
        flat = cue.flatten(1).to(torch.float32)
        mass = flat.sum(dim=1, keepdim=True)
        coords, frequencies = self.coords, self.frequencies
        # The zero cue has no centroid: its centroid features are those of (0, 0) and its mass 0.
        centroid = (flat @ coords) / mass.clamp_min(1e-6)  # (B, 2) in [-1, 1]
        angle = (centroid[:, :, None] * frequencies).flatten(1)
        x = torch.cat([flat, torch.sin(angle), torch.cos(angle), mass / flat.shape[1]], dim=1)
        return self.out(F.silu(self.hidden(x)))  # type: ignore[no-any-return]


class ProjectionHead(nn.Module):
    """MLP into the contrastive space, output L2-normalized (dot product = cosine)."""

    def __init__(self, d_in: int, hidden: int, d_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(x), dim=-1)


class FiLMHead(nn.Module):
    """(feature, residual cue, tau) -> (gamma, beta).

    hidden = silu(W_f f + W_c (E(h) - E(0)) + W_t t(tau) + b); [gamma, beta] = W_o hidden. The cue
    term is computed once per chunk (``cue_term``); only the feature and time terms run per step.
    W_o and its bias start at zero, so an untrained head outputs exactly gamma = beta = 0 and the
    steered flow is the frozen base's, bit for bit (ControlNet's zero-init residual)."""

    def __init__(self, config: AdapterConfig) -> None:
        super().__init__()
        self.per_position = config.modulation == "per_position"
        self.time_dim = config.time_embed_dim
        self.action_dim = config.action_dim
        h = config.film_hidden
        self.feature_in = nn.Linear(config.feature_dim, h, bias=False)
        self.cue_in = nn.Linear(config.cue_dim, h)
        self.time_in = nn.Linear(config.time_embed_dim, h, bias=False)
        self.out = nn.Linear(h, 2 * config.action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def cue_term(self, residual: torch.Tensor) -> torch.Tensor:
        return self.cue_in(residual)  # type: ignore[no-any-return]

    def time_term(self, tau: torch.Tensor) -> torch.Tensor:
        """(...,) flow times -> (..., hidden)."""
        return self.time_in(sincos_embedding(tau, self.time_dim))  # type: ignore[no-any-return]

    def forward(
        self, step_term: torch.Tensor, feature: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """step_term (B, hidden) = cue term + time term; feature (B, H, F). Returns gamma, beta
        of shape (B, D) or (B, H, D).

        This runs at every flow step, so it is written as three fused kernels (addmm or linear,
        SiLU, linear) rather than module calls: on one CPU thread that is 12 us instead of 60 us
        per step, which is what keeps steering within 5 % of unsteered sampling."""
        w_in = self.feature_in.weight
        if self.per_position:
            hidden = F.linear(feature, w_in) + step_term[:, None, :]
        else:
            hidden = torch.addmm(step_term, feature.mean(dim=1), w_in.t())
        out = F.linear(F.silu(hidden), self.out.weight, self.out.bias)
        d = self.action_dim
        return out[..., :d], out[..., d:]
