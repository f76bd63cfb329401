"""Tiny training runs and batches shared by the trainer tests: the smallest command line the
trainers accept, a random batch, and the weights of tiny bases trained with extra flags."""

from __future__ import annotations

from pathlib import Path

import torch

from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.train import train_base_main

# The smallest training run the trainers' command lines accept: 2 steps on 3 synthetic episodes.
TINY_RUN = ["--dataset", "synthetic:3", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1"]


def random_batch(size: int = 4, image: int = 16) -> Batch:
    """A batch of two cameras at ``image`` pixels, 7-dim states and 8-row chunks."""
    return Batch(
        images=torch.randint(0, 256, (size, 2, 3, image, image), dtype=torch.uint8),
        state=torch.randn(size, 7),
        actions=torch.randn(size, 8, 7),
        cue=torch.rand(size, 4, 4),
        episode=torch.arange(size),
        instructions=("a",) * size,
        deploy_instructions=(None,) * size,
    )


def tiny_base_weights(
    tmp_path: Path, runs: dict[str, list[str]]
) -> dict[str, dict[str, torch.Tensor]]:
    """Each run's extra flags on a tiny base with seed 0 -> the trained weights, by run name."""
    for name, extra in runs.items():
        argv = [*TINY_RUN, "--tiny", "--seed", "0", "--out", str(tmp_path / name), *extra]
        assert train_base_main(argv) == 0
    return {name: load_base(tmp_path / name).state_dict() for name in runs}
