"""Small transformer parts shared by the prefix encoder and the action expert."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (torch's own spelling)
from torch import nn


def sincos_embedding(tau: torch.Tensor, dim: int, min_period: float = 4e-3) -> torch.Tensor:
    """Sinusoidal embedding of flow time (any shape) -> (..., dim); periods from ``min_period``
    to 4, so both the coarse and the last fine steps of a 10-step flow are told apart."""
    half = dim // 2
    max_period = 4.0
    fraction = torch.linspace(0.0, 1.0, half, device=tau.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = tau.to(torch.float32)[..., None] * (2 * math.pi / period)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, w = x.shape
    return x.view(b, n, heads, w // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        q, k, v = (split_heads(t, self.heads) for t in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)
        return self.out(merge_heads(y))  # type: ignore[no-any-return]


class CrossAttention(nn.Module):
    """Queries from the chunk, keys and values from the prefix. ``memory_kv`` runs once per chunk
    (the runtime's KV cache); ``forward`` runs at every flow step against the cached tensors."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.kv(memory).chunk(2, dim=-1)
        return split_heads(k, self.heads).contiguous(), split_heads(v, self.heads).contiguous()

    def forward(
        self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        q = split_heads(self.q(x), self.heads)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)
        return self.out(merge_heads(y))  # type: ignore[no-any-return]


class MLP(nn.Module):
    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.up = nn.Linear(width, hidden)
        self.down = nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(F.gelu(self.up(x)))  # type: ignore[no-any-return]


class EncoderBlock(nn.Module):
    """Pre-norm self-attention block of the prefix encoder."""

    def __init__(self, width: int, heads: int, hidden: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = MLP(width, hidden)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), key_mask)
        return x + self.mlp(self.norm2(x))  # type: ignore[no-any-return]


class ExpertBlock(nn.Module):
    """Pre-norm block of the action expert: self-attention over the chunk positions,
    cross-attention to the prefix, MLP."""

    def __init__(self, width: int, heads: int, hidden: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.self_attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.cross_attn = CrossAttention(width, heads)
        self.norm3 = nn.LayerNorm(width)
        self.mlp = MLP(width, hidden)

    def forward(
        self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        x = x + self.self_attn(self.norm1(x))
        x = x + self.cross_attn(self.norm2(x), k, v, key_mask)
        return x + self.mlp(self.norm3(x))  # type: ignore[no-any-return]
