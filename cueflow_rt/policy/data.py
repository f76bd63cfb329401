"""The training-data interface: a ``torch.utils.data.Dataset`` of ``FlowSample`` dicts.

The simulator's corpora (and a LeRobot-format reader later) implement it; nothing here imports
them. One sample is one frame of one episode:

- ``images`` (cameras, 3, S, S) uint8: the policy's view of each camera
- ``state`` (state_dim,) float: joint positions (rad) and gripper opening (m)
- ``instruction``: the prompt the base is trained with
- ``actions`` (H, action_dim) float: the next H actions in raw units
- ``cue`` (rows, cols) float32: the episode's cue on the policy's patch grid, grounded once from
  the episode's first frame as the runtime does (training cue = deployment cue)
- ``episode`` (optional, int): frames of one episode share one cue, so contrastive losses mask
  same-episode pairs out of their negatives
- ``deploy_instruction`` (optional): the standardized prompt System 2 hands the base at
  deployment (target descriptor removed); adapter training conditions the base on it for part of
  the samples
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NotRequired, TypedDict

import numpy as np
import torch
from torch.utils.data import Dataset

from cueflow_rt.policy.action_frame import to_policy_frame
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.policy.tokenizer import WordTokenizer


class FlowSample(TypedDict):
    images: Any  # np.ndarray | torch.Tensor, uint8
    state: Any
    instruction: str
    actions: Any
    cue: Any
    episode: NotRequired[int]
    deploy_instruction: NotRequired[str]


@dataclass(frozen=True)
class Batch:
    images: torch.Tensor  # (B, cameras, 3, S, S) uint8
    state: torch.Tensor  # (B, state_dim) float32, raw
    actions: torch.Tensor  # (B, H, D) float32, raw
    cue: torch.Tensor  # (B, rows, cols) float32
    episode: torch.Tensor  # (B,) int64; unknown episodes get distinct negative ids
    instructions: tuple[str, ...]
    deploy_instructions: tuple[str | None, ...]
    state_keep: torch.Tensor | None = None  # (B,) bool: rows whose state token is attended to
    visual_keep: torch.Tensor | None = None  # (B, visual tokens) bool: image tokens attended to

    @property
    def size(self) -> int:
        return int(self.state.shape[0])

    def observation(
        self,
        tokenizer: WordTokenizer,
        instructions: Sequence[str] | None = None,
        visual_keep: torch.Tensor | None = None,
    ) -> Observation:
        """The model's input; ``visual_keep`` given here overrides the batch's own."""
        tokens, mask = tokenizer(list(instructions or self.instructions))
        keep = self.visual_keep if visual_keep is None else visual_keep
        return Observation(self.images, self.state, tokens, mask, keep, self.state_keep)

    def to(self, device: torch.device | str) -> Batch:
        return Batch(
            self.images.to(device),
            self.state.to(device),
            self.actions.to(device),
            self.cue.to(device),
            self.episode.to(device),
            self.instructions,
            self.deploy_instructions,
            None if self.state_keep is None else self.state_keep.to(device),
            None if self.visual_keep is None else self.visual_keep.to(device),
        )


def _tensor(x: Any, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def collate_samples(samples: Sequence[FlowSample]) -> Batch:
    """Stack samples into a ``Batch`` (use as a DataLoader ``collate_fn``)."""
    if not samples:
        raise ValueError("empty batch")
    episode = [int(s.get("episode", -1 - i)) for i, s in enumerate(samples)]
    if any(e < 0 for e in episode) and any(e >= 0 for e in episode):
        raise ValueError("either every sample names its episode or none does")
    return Batch(
        images=torch.stack([_tensor(s["images"], torch.uint8) for s in samples]),
        state=torch.stack([_tensor(s["state"], torch.float32) for s in samples]),
        actions=torch.stack([_tensor(s["actions"], torch.float32) for s in samples]),
        cue=torch.stack([_tensor(s["cue"], torch.float32) for s in samples]),
        episode=torch.tensor(episode, dtype=torch.int64),
        instructions=tuple(s["instruction"] for s in samples),
        deploy_instructions=tuple(s.get("deploy_instruction") for s in samples),
    )


@dataclass(frozen=True)
class NormalizationStats:
    action_mean: torch.Tensor
    action_std: torch.Tensor
    state_mean: torch.Tensor
    state_std: torch.Tensor


def compute_normalization(
    dataset: Dataset[FlowSample],
    max_samples: int = 4096,
    seed: int = 0,
    action_frame: str = "absolute",
) -> NormalizationStats:
    """Mean and std of actions (over samples and chunk positions, in ``action_frame``:
    ``policy/action_frame.py``) and of states, from up to ``max_samples`` samples drawn without
    replacement (all of a small dataset)."""
    n = len(dataset)  # type: ignore[arg-type]
    order = np.random.default_rng(seed).permutation(n)[:max_samples]
    chunks = torch.stack([_tensor(dataset[int(i)]["actions"], torch.float32) for i in order])
    states = torch.stack([_tensor(dataset[int(i)]["state"], torch.float32) for i in order])
    actions = to_policy_frame(chunks, states, action_frame).flatten(0, 1)
    return NormalizationStats(
        actions.mean(0),
        actions.std(0, unbiased=False),
        states.mean(0),
        states.std(0, unbiased=False),
    )
