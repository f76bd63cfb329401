"""The built-in flow-matching VLA: a CPU-sized pi0-like policy.

Prefix (once per chunk): a conv stem per camera (shared weights, a learned camera and position
embedding per token), word embeddings of the instruction and one state token go through a small
transformer encoder; each expert layer's cross-attention keys and values are computed from its
output and cached. Step (every flow step): the noisy chunk is embedded per position together
with the flow time (pi0's fusion MLP), runs through the expert (self-attention over positions,
cross-attention to the cached prefix, MLP), and the final norm's output - the feature - goes
through ``action_out`` to the velocity.

Actions and state are normalized with the training set's mean and std (buffers saved with the
weights); ``step`` works in normalized action space, as the adapter does.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from cueflow_rt.policy.action_frame import to_absolute, to_policy_frame
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.layers import EncoderBlock, ExpertBlock, sincos_embedding
from cueflow_rt.policy.protocol import Observation, PolicySpec


@dataclass(frozen=True, eq=False)
class PrefixCache:
    """Per expert layer (keys, values), each (B, heads, P, head_dim), and the key mask
    (B, 1, 1, P), True where a prefix token may be attended. Never written after creation."""

    keys: tuple[torch.Tensor, ...]
    values: tuple[torch.Tensor, ...]
    key_mask: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.key_mask.shape[0])

    def broadcast(self, batch: int) -> PrefixCache:
        """A batch-of-one prefix shared by ``batch`` rows (views, no copy): several noise draws
        of one observation encode it once."""
        if batch == self.batch_size:
            return self
        if self.batch_size != 1:
            raise ValueError(
                f"only a batch-of-one prefix broadcasts, this one has {self.batch_size}"
            )
        return PrefixCache(
            keys=tuple(k.expand(batch, *k.shape[1:]) for k in self.keys),
            values=tuple(v.expand(batch, *v.shape[1:]) for v in self.values),
            key_mask=self.key_mask.expand(batch, *self.key_mask.shape[1:]),
        )


STEM_NORM_GROUPS = 8


class ImageStem(nn.Module):
    """Stride-2 3x3 convs: (N, 3, S, S) uint8 -> (N, tokens, width). ``group_norm`` puts a
    GroupNorm (up to 8 groups) between each conv and its GELU: activations keep their scale
    whatever the image's brightness, and a batch-size-free norm trains and serves alike."""

    def __init__(self, channels: tuple[int, ...], width: int, group_norm: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers.append(nn.Conv2d(c_in, c, 3, stride=2, padding=1))
            if group_norm:
                layers.append(nn.GroupNorm(math.gcd(STEM_NORM_GROUPS, c), c))
            layers.append(nn.GELU())
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(torch.float32) * (2.0 / 255.0) - 1.0
        x = self.convs(x)
        return self.proj(x.flatten(2).transpose(1, 2))  # type: ignore[no-any-return]


class CueflowVLA(nn.Module):
    """Implements ``FlowPolicy[PrefixCache]``."""

    action_mean: torch.Tensor
    action_std: torch.Tensor
    state_mean: torch.Tensor
    state_std: torch.Tensor

    def __init__(self, config: BaseConfig) -> None:
        super().__init__()
        c = config
        self.config = c
        w = c.width
        # Prefix.
        self.stem = ImageStem(c.image_channels, w, c.stem_group_norm)
        self.visual_pos = nn.Parameter(torch.randn(c.num_visual_tokens, w) * 0.02)
        self.word_embed = nn.Embedding(len(c.vocab), w)
        self.word_pos = nn.Parameter(torch.randn(c.max_tokens, w) * 0.02)
        self.state_proj = nn.Linear(c.state_dim, w)
        self.prefix_blocks = nn.ModuleList(
            EncoderBlock(w, c.prefix_heads, 4 * w) for _ in range(c.prefix_depth)
        )
        self.prefix_norm = nn.LayerNorm(w)
        # Action expert.
        self.action_in = nn.Linear(c.action_dim, w)
        self.time_fuse_in = nn.Linear(w + c.time_embed_dim, w)
        self.time_fuse_out = nn.Linear(w, w)
        self.action_pos = nn.Parameter(torch.randn(c.horizon, w) * 0.02)
        self.expert_blocks = nn.ModuleList(
            ExpertBlock(w, c.expert_heads, c.expert_mlp) for _ in range(c.expert_depth)
        )
        self.expert_norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, c.action_dim)
        # Normalization (identity until set from a dataset).
        self.register_buffer("action_mean", torch.zeros(c.action_dim))
        self.register_buffer("action_std", torch.ones(c.action_dim))
        self.register_buffer("state_mean", torch.zeros(c.state_dim))
        self.register_buffer("state_std", torch.ones(c.state_dim))

    # ---- FlowPolicy ------------------------------------------------------------------------

    @property
    def spec(self) -> PolicySpec:
        c = self.config
        return PolicySpec(
            horizon=c.horizon,
            action_dim=c.action_dim,
            real_action_dim=c.action_dim,
            feature_dim=c.width,
            num_steps=c.num_steps,
            execution_horizon=c.execution_horizon,
        )

    def encode_prefix(self, obs: Observation) -> PrefixCache:
        with torch.no_grad():
            return self.prefix(obs)

    def step(
        self, prefix: PrefixCache, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        feature = self.expert_feature(prefix, x, tau)
        return self.action_out(feature), feature

    # ---- parts -----------------------------------------------------------------------------

    def prefix(self, obs: Observation) -> PrefixCache:
        """The prefix with autograd as the caller has it (base training needs the gradient)."""
        c = self.config
        b = obs.batch_size
        images = obs.images.reshape(b * c.num_cameras, *obs.images.shape[2:])
        visual = self.stem(images).reshape(b, c.num_visual_tokens, -1) + self.visual_pos
        words = self.word_embed(obs.tokens) + self.word_pos[: obs.tokens.shape[1]]
        state = (obs.state.to(torch.float32) - self.state_mean) / self.state_std
        state_token = self.state_proj(state)[:, None, :]
        tokens = torch.cat([visual, words, state_token], dim=1)
        visual_keep = obs.visual_keep
        if visual_keep is None:
            visual_keep = torch.ones(b, c.num_visual_tokens, dtype=torch.bool, device=tokens.device)
        if obs.state_keep is None:
            state_keep = torch.ones(b, 1, dtype=torch.bool, device=tokens.device)
        else:
            state_keep = obs.state_keep.to(device=tokens.device, dtype=torch.bool)[:, None]
        keep = torch.cat([visual_keep, obs.token_mask.to(torch.bool), state_keep], dim=1)
        key_mask = keep[:, None, None, :]
        for block in self.prefix_blocks:
            tokens = block(tokens, key_mask)
        memory = self.prefix_norm(tokens)
        kv = [
            typing.cast(ExpertBlock, blk).cross_attn.memory_kv(memory) for blk in self.expert_blocks
        ]
        return PrefixCache(
            keys=tuple(k for k, _ in kv), values=tuple(v for _, v in kv), key_mask=key_mask
        )

    def expert_feature(
        self, prefix: PrefixCache, x: torch.Tensor, tau: torch.Tensor
    ) -> torch.Tensor:
        c = self.config
        b, h, _ = x.shape
        tau = tau.to(device=x.device, dtype=torch.float32)
        if tau.dim() == 1:
            tau = tau[:, None].expand(b, h)
        time = sincos_embedding(tau, c.time_embed_dim)
        tokens = torch.cat([self.action_in(x), time], dim=-1)
        tokens = self.time_fuse_out(F.silu(self.time_fuse_in(tokens))) + self.action_pos[:h]
        for block, k, v in zip(self.expert_blocks, prefix.keys, prefix.values, strict=True):
            tokens = block(tokens, k, v, prefix.key_mask)
        return self.expert_norm(tokens)  # type: ignore[no-any-return]

    # ---- normalization ---------------------------------------------------------------------

    def set_normalization(
        self,
        action_mean: torch.Tensor,
        action_std: torch.Tensor,
        state_mean: torch.Tensor,
        state_std: torch.Tensor,
    ) -> None:
        # A constant dimension (the gripper in a corpus that never grasps) must not divide by 0.
        floor = 1e-3
        with torch.no_grad():
            self.action_mean.copy_(action_mean)
            self.action_std.copy_(action_std.clamp_min(floor))
            self.state_mean.copy_(state_mean)
            self.state_std.copy_(state_std.clamp_min(floor))

    def normalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Absolute targets (B, H, D) -> the normalized space the flow runs in; ``state``
        (B, state_dim, raw units) is the observation's, needed by a delta-frame base."""
        frame = self.config.action_frame
        return (to_policy_frame(actions, state, frame) - self.action_mean) / self.action_std

    def unnormalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The inverse of :meth:`normalize_actions`: absolute targets in raw units."""
        frame = self.config.action_frame
        return to_absolute(actions * self.action_std + self.action_mean, state, frame)

    # ---- sizes -----------------------------------------------------------------------------

    def expert_parameters(self) -> list[nn.Parameter]:
        """Everything that runs at every flow step (the per-step budget's parameters)."""
        modules: list[nn.Module] = [
            self.action_in,
            self.time_fuse_in,
            self.time_fuse_out,
            self.expert_norm,
            self.action_out,
            *self.expert_blocks,
        ]
        params = [p for m in modules for p in m.parameters()]
        return [*params, self.action_pos]


def count_parameters(params: object) -> int:
    if isinstance(params, nn.Module):
        return sum(p.numel() for p in params.parameters())
    assert isinstance(params, list)
    return sum(int(p.numel()) for p in params)
