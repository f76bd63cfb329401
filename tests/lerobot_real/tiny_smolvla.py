"""A tiny random SmolVLA built fully offline with real LeRobot 0.4.4: the VLM directory that
``vlm_model_name`` names (a SmolVLM config, a word-level tokenizer with SmolVLM's image tokens,
its image and video processors) is written here, so neither the hub nor a cache is read; the
policy is saved with LeRobot's own pre- and post-processors (normalizer statistics included),
as ``lerobot-train`` saves a checkpoint. Imported only where lerobot is installed."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ["HF_HUB_OFFLINE"] = "1"  # before transformers or lerobot import
os.environ["TRANSFORMERS_OFFLINE"] = "1"

import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.policies.smolvla.processor_smolvla import (
    make_smolvla_pre_post_processors,
)
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import (
    PreTrainedTokenizerFast,
    SmolVLMConfig,
    SmolVLMImageProcessor,
    SmolVLMProcessor,
    SmolVLMVideoProcessor,
)

IMAGE_TOKENS = {
    "image_token": "<image>",
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
WORDS = [
    "pick",
    "up",
    "put",
    "the",
    "a",
    "red",
    "blue",
    "green",
    "yellow",
    "bag",
    "cube",
    "box",
    "give",
    "me",
    "to",
    "left",
    "right",
    "of",
    "on",
    "in",
]
SIDE = 32  # the cameras' and the VLM's image side
STATE_DIM = ACTION_DIM = 7
PADDED_DIM = 8
CHUNK = 8
STEPS = 5
CAMERAS = ("observation.images.front", "observation.images.wrist")


def write_vlm(directory: Path) -> Path:
    """A SmolVLM directory with random-weight-ready config, tokenizer and processors."""
    directory.mkdir(parents=True, exist_ok=True)
    vocab = {t: i for i, t in enumerate(["<pad>", "<unk>", *IMAGE_TOKENS.values(), *WORDS])}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token="<pad>",
        unk_token="<unk>",
        extra_special_tokens=IMAGE_TOKENS,
    )
    text = {
        "model_type": "llama",
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 8,
        "vocab_size": len(vocab),
        "max_position_embeddings": 256,
        "pad_token_id": 0,
    }
    vision = {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 1,
        "num_attention_heads": 2,
        "image_size": SIDE,
        "patch_size": 8,
    }
    SmolVLMConfig(
        text_config=text,
        vision_config=vision,
        scale_factor=2,
        image_token_id=vocab["<image>"],
        vocab_size=len(vocab),
    ).save_pretrained(directory)
    size = {"longest_edge": SIDE}
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=size, max_image_size=size),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=4,
    ).save_pretrained(directory)
    return directory


def normalizer_stats(seed: int = 1) -> dict[str, dict[str, torch.Tensor]]:
    """Every statistic LeRobot's normalizer may ask for, for the state and the action."""
    g = torch.Generator().manual_seed(seed)
    out: dict[str, dict[str, torch.Tensor]] = {}
    for feature in ("observation.state", "action"):
        low = torch.randn(STATE_DIM, generator=g) - 1.0
        high = low + torch.rand(STATE_DIM, generator=g) * 2.0 + 0.5
        mid = (low + high) / 2
        out[feature] = {
            "mean": mid,
            "std": torch.rand(STATE_DIM, generator=g) + 0.5,
            "min": low,
            "max": high,
            "q01": low + 0.05,
            "q99": high - 0.05,
            "q10": low + 0.2,
            "q90": high - 0.2,
        }
    return out


def smolvla_config(
    vlm: Path,
    cameras: Sequence[str] = CAMERAS,
    camera_shape: tuple[int, int, int] = (3, SIDE, SIDE),
    **overrides: Any,
) -> SmolVLAConfig:
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        **{key: PolicyFeature(FeatureType.VISUAL, camera_shape) for key in cameras},
    }
    fields: dict[str, Any] = {
        "vlm_model_name": str(vlm),
        "load_vlm_weights": False,
        "num_vlm_layers": 2,
        "chunk_size": CHUNK,
        "n_action_steps": CHUNK,
        "max_state_dim": PADDED_DIM,
        "max_action_dim": PADDED_DIM,
        "resize_imgs_with_padding": (SIDE, SIDE),
        "tokenizer_max_length": 12,
        "num_steps": STEPS,
        "input_features": features,
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        "device": "cpu",
        "normalization_mapping": {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        },
    }
    fields.update(overrides)
    return SmolVLAConfig(**fields)


def save_smolvla(
    directory: Path,
    config: SmolVLAConfig,
    stats: dict[str, dict[str, torch.Tensor]] | None = None,
    seed: int = 0,
) -> SmolVLAPolicy:
    """A random SmolVLA saved as a pretrained directory with its processors."""
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(config).eval()
    policy.save_pretrained(directory)
    pre, post = make_smolvla_pre_post_processors(policy.config, stats or normalizer_stats())
    pre.save_pretrained(directory)
    post.save_pretrained(directory)
    return policy
