"""A STAND-IN for LeRobot's SmolVLA flow model, small enough for CPU tests, for the tests that
run in the project's venv, which has no LeRobot. Not LeRobot code, and not shipped: the tests
against the real package are in tests/lerobot_real/ (run in .venv-lerobot).

Why a stand-in: LeRobot 0.4.4 (the last release for Python 3.11) pins torch < 2.11 and
transformers < 5, so it cannot share the project's environment (its own takes about 8.4 GB),
and SmolVLA's constructor reads its VLM config and processor by name even with random weights.
The main venv's tests run :mod:`cueflow_rt.policy.lerobot_flow` against this module.

What it reproduces (LeRobot 0.4.4's ``VLAFlowMatching``, learned from its source, written anew):
the call signatures and tensor shapes the wrapper depends on.

- ``embed_prefix(images, img_masks, lang_tokens, lang_masks, state)`` -> (embs, pad_masks,
  att_masks): image tokens, language tokens scaled by sqrt(width), one state token.
- ``embed_suffix(noisy_actions, timestep)``: ``action_in_proj``, a sine-cosine time embedding,
  the ``action_time_mlp_in``/``_out`` fusion.
- ``vlm_with_expert.forward(attention_mask, position_ids, past_key_values, inputs_embeds,
  use_cache, fill_kv_cache)`` -> ([prefix_out, suffix_out], past_key_values), with the 0.4.4
  dict cache ``{layer: {"key_states", "value_states"}}``: filled on the prefix pass, read (never
  written) on the suffix passes. Layer 0 is joint attention over [prefix K/V; suffix K/V],
  layer 1 cross-attention to the prefix K/V re-projected to the expert's width, as SmolVLA
  interleaves them. The expert's final norm ends the suffix stack.
- ``denoise_step(prefix_pad_masks, past_key_values, x_t, timestep)``: the last ``chunk_size``
  suffix tokens, cast to float32, through ``action_out_proj`` - whose input is the feature.
- ``sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=None)``: LeRobot
  0.4.4's own loop - ``dt = -1/N`` (a Python float); for step k in 0..N-1 the time is
  recomputed as ``1 + k*dt`` (not accumulated) and passed as a float32 tensor; ``denoise_step``
  is called with keyword arguments; ``x_t = x_t + dt * v_t`` (a new tensor, not in place).
- ``empty_cameras``: extra ``observation.images.empty_camera_{i}`` features in the saved
  config, as LeRobot's ``validate_features`` adds them; the model takes one more image each.
- ``per_position_time`` (off by default, as in 0.4.4): the time embedding takes a (B, H) time,
  one per action token, as LeRobot's pi0.5 does for training-time real-time chunking. Off, a
  (B, H) time raises as 0.4.4's embedding does.
- ``forward(...)`` the training loss: x_t = t*noise + (1-t)*actions, target noise - actions.

:class:`StandinSmolVLAPolicy` is the policy-level shell (``.model``, ``.config``) with
``save_pretrained``/``from_pretrained`` writing a LeRobot-shaped pretrained directory:
``config.json`` (``type`` :data:`STANDIN_TYPE`, ``chunk_size``, ``max_action_dim``,
``input_features``/``output_features``, ``normalization_mapping``), ``model.safetensors``, and
the normalizer statistics as LeRobot's preprocessor saves them
(``policy_preprocessor_step_0_normalizer_processor.safetensors``, keys ``<feature>.<stat>``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as F  # noqa: N812
from safetensors.torch import load_file, save_file
from torch import nn

from cueflow_rt.policy.lerobot_flow import register_policy_builder
from cueflow_rt.policy.tokenizer import DEFAULT_VOCAB, WordTokenizer

STANDIN_TYPE = "cueflow_standin_smolvla"
NORMALIZER_FILE = "policy_preprocessor_step_0_normalizer_processor.safetensors"
KVCache = dict[int, dict[str, torch.Tensor]]


@dataclass(frozen=True)
class StandinConfig:
    chunk_size: int = 8
    max_action_dim: int = 8  # actions are zero-padded to this, as LeRobot pads to 32
    max_state_dim: int = 8
    action_dim: int = 7  # the dataset's (un-padded) action and state dims
    state_dim: int = 7
    num_steps: int = 10
    camera_keys: tuple[str, ...] = ("observation.images.cam0",)  # the real cameras, in order
    empty_cameras: int = 0  # placeholder cameras the model takes after the real ones
    per_position_time: bool = False
    image_size: int = 32  # the model's input resolution (images are resized with padding)
    patch: int = 8
    vlm_width: int = 32
    expert_width: int = 24  # SmolVLA: 0.75 x the VLM text width
    heads: int = 4
    kv_heads: int = 2
    head_dim: int = 8
    tokenizer_max_length: int = 12
    vocab: tuple[str, ...] = DEFAULT_VOCAB
    min_period: float = 4e-3
    max_period: float = 4.0
    use_cache: bool = True
    normalization_mapping: dict[str, str] = field(
        default_factory=lambda: {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    )

    @property
    def num_cameras(self) -> int:
        return len(self.camera_keys)

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch) ** 2


def sincos_time(t: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """(B,) -> (B, dim): sin and cos at periods spaced geometrically from min to max."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** frac
    angle = (2 * math.pi / period)[None, :] * t.to(torch.float64)[:, None]
    return torch.cat([angle.sin(), angle.cos()], dim=1)


def attention_2d(pad: torch.Tensor, blocks: torch.Tensor) -> torch.Tensor:
    """Block-causal mask (B, L, L): query i sees key j when j's block number (cumsum of
    ``blocks``) is <= i's and both are real tokens."""
    c = torch.cumsum(blocks.to(torch.int64), dim=1)
    return (c[:, None, :] <= c[:, :, None]) & (pad[:, None, :] & pad[:, :, None])


def rotate(x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """Rotary position embedding of x (B, L, heads, hd) at integer positions (B, L)."""
    half = x.shape[-1] // 2
    freq = 10_000.0 ** (-torch.arange(half, dtype=torch.float32, device=x.device) / half)
    angle = positions.to(torch.float32)[..., None, None] * freq
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * angle.cos() - x2 * angle.sin(), x2 * angle.cos() + x1 * angle.sin()], -1)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """q (B, Lq, H, hd), k/v (B, Lk, KV, hd) with grouped heads, mask (B, Lq, Lk) bool."""
    groups = q.shape[2] // k.shape[2]
    k, v = k.repeat_interleave(groups, dim=2), v.repeat_interleave(groups, dim=2)
    # A large negative bias, not -inf: a padded query that sees no key gets uniform weights
    # instead of NaN (which would reach every token through the cached values).
    bias = torch.where(mask, 0.0, -1e9).to(q.dtype)[:, None]
    out = F.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=bias
    )
    return out.transpose(1, 2).flatten(2)


class Layer(nn.Module):
    """A pre-norm transformer layer; ``kv_in`` is the width its key/value projections read."""

    def __init__(self, c: StandinConfig, width: int, kv_in: int | None = None) -> None:
        super().__init__()
        self.input_layernorm = nn.RMSNorm(width)
        self.q_proj = nn.Linear(width, c.heads * c.head_dim, bias=False)
        self.k_proj = nn.Linear(kv_in or width, c.kv_heads * c.head_dim, bias=False)
        self.v_proj = nn.Linear(kv_in or width, c.kv_heads * c.head_dim, bias=False)
        self.o_proj = nn.Linear(c.heads * c.head_dim, width, bias=False)
        self.post_attention_layernorm = nn.RMSNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width)
        )
        self.head_dim = c.head_dim

    def heads(self, proj: nn.Linear, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = proj(x)
        return out.reshape(*out.shape[:-1], -1, self.head_dim)

    def finish(self, x: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
        projected: torch.Tensor = self.o_proj(attended)
        x = x + projected
        mlp: torch.Tensor = self.mlp(self.post_attention_layernorm(x))
        return x + mlp


class StandinVLMWithExpert(nn.Module):
    """The VLM (patch embedding, text embedding, 2 layers, norm) and the action expert (2 layers,
    norm); ``forward`` runs either the prefix (filling the cache) or the suffix (reading it)."""

    def __init__(self, c: StandinConfig) -> None:
        super().__init__()
        self.config = c
        w, e = c.vlm_width, c.expert_width
        self.patch_embed = nn.Conv2d(3, w, c.patch, stride=c.patch)
        self.embed_tokens = nn.Embedding(len(c.vocab), w)
        self.vlm_layers = nn.ModuleList(Layer(c, w) for _ in range(2))
        self.vlm_norm = nn.RMSNorm(w)
        kv = c.kv_heads * c.head_dim
        # Layer 0 joins the prefix's keys (already expert-sized heads); layer 1 re-projects them.
        self.expert_layers = nn.ModuleList([Layer(c, e), Layer(c, e, kv_in=kv)])
        self.expert_norm = nn.RMSNorm(e)
        self.expert_hidden_size = e

    def embed_image(self, image: torch.Tensor) -> torch.Tensor:
        patches: torch.Tensor = self.patch_embed(image)
        return patches.flatten(2).transpose(1, 2)

    def embed_language_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        embedded: torch.Tensor = self.embed_tokens(tokens)
        return embedded

    def forward(
        self,
        attention_mask: torch.Tensor,
        position_ids: torch.Tensor,
        past_key_values: KVCache | None,
        inputs_embeds: list[torch.Tensor | None],
        use_cache: bool,
        fill_kv_cache: bool,
    ) -> tuple[list[torch.Tensor | None], KVCache | None]:
        prefix, suffix = inputs_embeds
        if prefix is not None and suffix is None:  # the prefix pass
            cache: KVCache = {}
            x = prefix
            for i, layer in enumerate(cast(list[Layer], list(self.vlm_layers))):
                h = layer.input_layernorm(x)
                q = rotate(layer.heads(layer.q_proj, h), position_ids)
                k = rotate(layer.heads(layer.k_proj, h), position_ids)
                v = layer.heads(layer.v_proj, h)
                if use_cache and fill_kv_cache:
                    cache[i] = {"key_states": k, "value_states": v}
                x = layer.finish(x, attend(q, k, v, attention_mask))
            return [self.vlm_norm(x), None], (cache if use_cache else None)
        if suffix is None or prefix is not None or past_key_values is None:
            raise ValueError("the stand-in runs the prefix alone, or the suffix on a cache")
        x = suffix
        p = past_key_values[0]["key_states"].shape[1]
        for i, layer in enumerate(cast(list[Layer], list(self.expert_layers))):
            h = layer.input_layernorm(x)
            q = rotate(layer.heads(layer.q_proj, h), position_ids)
            pk, pv = past_key_values[i]["key_states"], past_key_values[i]["value_states"]
            if i == 0:  # joint attention: [prefix; suffix] keys, concatenated, never stored
                k = torch.cat([pk, rotate(layer.heads(layer.k_proj, h), position_ids)], dim=1)
                v = torch.cat([pv, layer.heads(layer.v_proj, h)], dim=1)
                mask = attention_mask
            else:  # cross-attention to the prefix, re-projected to the expert's heads
                k = layer.heads(layer.k_proj, pk.flatten(2))
                v = layer.heads(layer.v_proj, pv.flatten(2))
                mask = attention_mask[:, :, :p]
            x = layer.finish(x, attend(q, k, v, mask))
        return [None, self.expert_norm(x)], past_key_values


class StandinVLAFlowMatching(nn.Module):
    """The flow model (LeRobot's ``VLAFlowMatching`` call signatures)."""

    def __init__(self, config: StandinConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.vlm_with_expert = StandinVLMWithExpert(c)
        e = self.vlm_with_expert.expert_hidden_size
        self.state_proj = nn.Linear(c.max_state_dim, c.vlm_width)
        self.action_in_proj = nn.Linear(c.max_action_dim, e)
        self.action_out_proj = nn.Linear(e, c.max_action_dim)
        self.action_time_mlp_in = nn.Linear(2 * e, e)
        self.action_time_mlp_out = nn.Linear(e, e)

    def sample_noise(self, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
        return torch.normal(0.0, 1.0, size=shape, dtype=torch.float32, device=device)

    def embed_prefix(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        state: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        embs, pads, blocks = [], [], []
        for img, img_mask in zip(images, img_masks, strict=True):
            tokens = self.vlm_with_expert.embed_image(img)
            tokens = tokens * math.sqrt(tokens.shape[-1])
            embs.append(tokens)
            pads.append(img_mask[:, None].expand(tokens.shape[0], tokens.shape[1]))
            blocks += [0] * tokens.shape[1]
        lang = self.vlm_with_expert.embed_language_tokens(lang_tokens)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(lang_masks.to(torch.bool))
        blocks += [0] * lang.shape[1]
        state_token = self.state_proj(state)[:, None, :]
        embs.append(state_token)
        pads.append(torch.ones(state.shape[0], 1, dtype=torch.bool, device=state.device))
        blocks += [1]  # image and language tokens do not see the state
        b = state.shape[0]
        att = torch.tensor(blocks, dtype=torch.bool, device=state.device)[None].expand(b, -1)
        return torch.cat(embs, dim=1), torch.cat(pads, dim=1), att

    def embed_suffix(
        self, noisy_actions: torch.Tensor, timestep: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        emb = self.action_in_proj(noisy_actions)
        b, h = emb.shape[:2]
        if timestep.dim() == 2 and c.per_position_time:  # one time per action token
            flat = sincos_time(timestep.reshape(-1), emb.shape[-1], c.min_period, c.max_period)
            time = flat.reshape(b, h, -1).to(emb.dtype)
        elif timestep.dim() == 1:
            time = sincos_time(timestep, emb.shape[-1], c.min_period, c.max_period).to(emb.dtype)
            time = time[:, None, :].expand_as(emb)
        else:
            raise ValueError("The time tensor must be of shape (batch_size, )")
        fused = torch.cat([emb, time], dim=2)
        fused = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(fused)))
        pad = torch.ones(b, h, dtype=torch.bool, device=fused.device)
        att = torch.ones(b, h, dtype=fused.dtype, device=fused.device)  # each action its own block
        return fused, pad, att

    def _prefix_cache(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        state: torch.Tensor,
    ) -> tuple[torch.Tensor, KVCache | None]:
        embs, pad, att = self.embed_prefix(images, img_masks, lang_tokens, lang_masks, state)
        _, cache = self.vlm_with_expert.forward(
            attention_mask=attention_2d(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=self.config.use_cache,
            fill_kv_cache=True,
        )
        return pad, cache

    def sample_actions(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        state: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        b = state.shape[0]
        if noise is None:
            c = self.config
            noise = self.sample_noise((b, c.chunk_size, c.max_action_dim), state.device)
        prefix_pad_masks, past_key_values = self._prefix_cache(
            images, img_masks, lang_tokens, lang_masks, state
        )
        num_steps = self.config.num_steps
        dt = -1.0 / num_steps
        x_t = noise
        for step in range(num_steps):
            time = 1.0 + step * dt  # recomputed each step, as 0.4.4 does
            timestep = torch.tensor(time, dtype=torch.float32, device=state.device).expand(b)
            v_t = self.denoise_step(
                x_t=x_t,
                prefix_pad_masks=prefix_pad_masks,
                past_key_values=past_key_values,
                timestep=timestep,
            )
            x_t = x_t + dt * v_t
        return x_t

    def denoise_step(
        self,
        prefix_pad_masks: torch.Tensor,
        past_key_values: KVCache | None,
        x_t: torch.Tensor,
        timestep: torch.Tensor,
    ) -> torch.Tensor:
        embs, pad, att = self.embed_suffix(x_t, timestep)
        b, s = pad.shape
        to_prefix = prefix_pad_masks[:, None, :].expand(b, s, prefix_pad_masks.shape[1])
        mask = torch.cat([to_prefix, attention_2d(pad, att)], dim=2)
        positions = prefix_pad_masks.sum(dim=-1)[:, None] + torch.cumsum(pad, dim=1) - 1
        outputs, _ = self.vlm_with_expert.forward(
            attention_mask=mask,
            position_ids=positions,
            past_key_values=past_key_values,
            inputs_embeds=[None, embs],
            use_cache=self.config.use_cache,
            fill_kv_cache=False,
        )
        suffix_out = outputs[1]
        assert suffix_out is not None
        suffix_out = suffix_out[:, -self.config.chunk_size :].to(torch.float32)
        velocity: torch.Tensor = self.action_out_proj(suffix_out)
        return velocity

    def forward(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        state: torch.Tensor,
        actions: torch.Tensor,
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-element flow-matching loss (B, H, D) - a full pass, for fitting the stand-in."""
        if noise is None:
            noise = torch.randn_like(actions)
        if time is None:
            time = 0.001 + 0.999 * torch.rand(actions.shape[0], device=actions.device)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        pad, cache = self._prefix_cache(images, img_masks, lang_tokens, lang_masks, state)
        v_t = self.denoise_step(pad, cache, x_t, time)
        return F.mse_loss(v_t, noise - actions, reduction="none")


class StandinSmolVLAPolicy(nn.Module):
    """The policy-level shell: ``.model`` (the flow model), ``.config``, a pretrained directory."""

    def __init__(self, config: StandinConfig, stats: dict[str, torch.Tensor] | None = None):
        super().__init__()
        self.config = config
        self.model = StandinVLAFlowMatching(config)
        self.stats = dict(stats or {})  # "<feature>.<stat>" -> tensor, LeRobot's flat layout

    def save_pretrained(self, directory: str | Path) -> Path:
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        c = self.config
        fields = asdict(c)
        fields["vocab"] = list(c.vocab)
        fields["camera_keys"] = list(c.camera_keys)
        config = {
            "type": STANDIN_TYPE,
            **fields,
            "input_features": {
                "observation.state": {"type": "STATE", "shape": [c.state_dim]},
                **{
                    key: {"type": "VISUAL", "shape": [3, c.image_size, c.image_size]}
                    for key in c.camera_keys
                },
                **{
                    f"observation.images.empty_camera_{i}": {
                        "type": "VISUAL",
                        "shape": [3, c.image_size, c.image_size],
                    }
                    for i in range(c.empty_cameras)
                },
            },
            "output_features": {"action": {"type": "ACTION", "shape": [c.action_dim]}},
            "resize_imgs_with_padding": [c.image_size, c.image_size],
        }
        (path / "config.json").write_text(json.dumps(config, indent=1) + "\n")
        weights = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        save_file({f"model.{k}": v for k, v in weights.items()}, str(path / "model.safetensors"))
        if self.stats:
            stats = {k: v.detach().cpu().contiguous() for k, v in self.stats.items()}
            save_file(stats, str(path / NORMALIZER_FILE))
        return path

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> StandinSmolVLAPolicy:
        path = Path(directory)
        raw: dict[str, Any] = json.loads((path / "config.json").read_text())
        if raw.get("type") != STANDIN_TYPE:
            raise ValueError(f"{path} is not a stand-in checkpoint (type {raw.get('type')!r})")
        names = set(StandinConfig.__dataclass_fields__)
        kwargs = {k: v for k, v in raw.items() if k in names}
        kwargs["vocab"] = tuple(kwargs.get("vocab", DEFAULT_VOCAB))
        kwargs["camera_keys"] = tuple(kwargs.get("camera_keys", StandinConfig.camera_keys))
        config = StandinConfig(**kwargs)
        stats_path = path / NORMALIZER_FILE
        stats = load_file(str(stats_path)) if stats_path.exists() else None
        policy = cls(config, stats)
        state = load_file(str(path / "model.safetensors"))
        prefix = "model."
        policy.model.load_state_dict(
            {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}, strict=True
        )
        return policy.eval()


def build_standin(path: Path, config: dict[str, Any]) -> tuple[nn.Module, WordTokenizer]:
    """The loader's builder for :data:`STANDIN_TYPE` directories (the model and its word
    tokenizer)."""
    standin = StandinSmolVLAPolicy.from_pretrained(path)
    c = standin.config
    return standin.model, WordTokenizer(c.vocab, c.tokenizer_max_length)


# Importing the stand-in makes its directories loadable by load_lerobot_policy / lerobot:DIR.
register_policy_builder(STANDIN_TYPE, build_standin)
