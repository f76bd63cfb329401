"""An auxiliary grounding head on the base's prefix: from the prefix encoder's output tokens of
the third-person camera it predicts the cued bag's heatmap on the cue's patch grid (each visual
token predicts the ``f x f`` cells it covers); the loss is the cross-entropy between the softmax
over the grid and the normalized cue. Trained beside the base, never used at inference.

Two objectives use it. The VP-VLA-style baseline (``baselines/visual_prompt.py``) draws the cue
into the image and trains the prefix to find the drawing. Language grounding
(``policy/train.py``, ``--language-grounding W``) leaves the image alone: the only thing that
says which bag is meant is the instruction, so the head trains the prefix to read it.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from safetensors.torch import load_file, save_file
from torch import nn

from cueflow_rt.policy.checkpoint import write_file
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.model import CueflowVLA

HEAD_FILE = "grounding_head.safetensors"


class GroundingHead(nn.Module):
    """Prefix tokens of the prompted camera -> cue-grid logits (the auxiliary grounding head)."""

    def __init__(self, config: BaseConfig, camera: int = 0) -> None:
        super().__init__()
        tokens = config.image_tokens_per_camera
        side = math.isqrt(tokens)
        rows, cols = config.cue_grid
        if side * side != tokens or rows % side or cols % side or rows != cols:
            raise ValueError(
                f"{tokens} visual tokens per camera do not tile the {rows}x{cols} cue grid"
            )
        self.side, self.factor, self.camera = side, rows // side, camera
        self.tokens = tokens
        self.norm = nn.LayerNorm(config.width)
        self.out = nn.Linear(config.width, self.factor * self.factor)

    def forward(self, memory: torch.Tensor) -> torch.Tensor:
        """(B, P, width) prefix output (visual tokens first, camera by camera) -> (B, R, R)."""
        start = self.camera * self.tokens
        visual = memory[:, start : start + self.tokens]
        logits: torch.Tensor = self.out(self.norm(visual))  # (B, side*side, f*f)
        b, s, f = logits.shape[0], self.side, self.factor
        grid = logits.reshape(b, s, s, f, f).permute(0, 1, 3, 2, 4)
        return grid.reshape(b, s * f, s * f)


def grounding_loss(logits: torch.Tensor, cues: torch.Tensor) -> torch.Tensor:
    """Cross-entropy between softmax(logits) over the grid and the cue as a distribution;
    zero cues (no target) are left out. Zero when no sample has a cue."""
    flat_logits = logits.flatten(1)
    target = cues.flatten(1).clamp_min(0)
    total = target.sum(dim=1)
    keep = total > 0
    if not bool(keep.any()):
        return flat_logits.sum() * 0.0
    p = target[keep] / total[keep, None]
    return -(p * F.log_softmax(flat_logits[keep], dim=1)).sum(dim=1).mean()


class PrefixTap:
    """Captures the prefix encoder's output (``prefix_norm``) on every forward pass."""

    def __init__(self, model: CueflowVLA) -> None:
        self.memory: torch.Tensor | None = None
        self._handle = model.prefix_norm.register_forward_hook(self._hook)

    def _hook(self, module: nn.Module, args: object, output: torch.Tensor) -> None:
        self.memory = output

    def close(self) -> None:
        self._handle.remove()


def save_head(directory: str | Path, head: GroundingHead) -> None:
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}
    write_file(
        path, HEAD_FILE, lambda tmp: save_file(tensors, str(tmp))
    )  # in the checkpoint's unit


def load_head(directory: str | Path, config: BaseConfig) -> GroundingHead:
    head = GroundingHead(config)
    head.load_state_dict(load_file(str(Path(directory) / HEAD_FILE)), strict=True)
    return head


def head_for_run(
    model: CueflowVLA, out: str | Path, resuming: bool
) -> tuple[GroundingHead, PrefixTap]:
    """A run's head (the saved one when it resumes, else a fresh one) on the model's device, in
    training mode, and the tap that hands it the model's prefix."""
    head = load_head(out, model.config) if resuming else GroundingHead(model.config)
    return head.to(next(model.parameters()).device).train(), PrefixTap(model)


__all__ = [
    "HEAD_FILE",
    "GroundingHead",
    "PrefixTap",
    "grounding_loss",
    "head_for_run",
    "load_head",
    "save_head",
]
