"""The scale of the Gaussian noise a flow policy's chunk is integrated from and the number of
draws a chunk averages, checked once for every entry point (the predictor, `cueflow serve`,
`cueflow demo`, the evaluation commands), and the evaluation commands' seed of that noise.
Free of torch, so that a command's ``--help`` and its refusals answer at once."""

from __future__ import annotations

import argparse
import math


def check_noise_scale(noise_scale: float) -> None:
    """ValueError unless the noise's scale is a finite number >= 0."""
    if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
        raise ValueError(f"noise_scale must be a finite number >= 0, got {noise_scale}")


def check_chunk_samples(samples: int) -> None:
    """ValueError unless the noise draws per chunk are an integer >= 1."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")


def chunk_samples_arg(text: str) -> int:
    """The argparse type of ``--chunk-samples`` and the evaluation's ``--flow-steps``: an
    integer >= 1."""
    try:
        value = int(text)
        check_chunk_samples(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"an integer >= 1, got {text!r}") from None
    return value


def noise_scale_arg(text: str) -> float:
    """The argparse type of ``--noise-scale``: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    try:
        check_noise_scale(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}") from None
    return value


def noise_seed_arg(text: str) -> int | None:
    """The argparse type of the evaluation commands' ``--noise-seed``: an integer >= 0 (every
    episode starts from that seed's noise), or ``episode`` (None: each scene's own seed)."""
    if text == "episode":
        return None
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"an integer >= 0 or 'episode', got {text!r}")
    return value


def episode_noise_seed(noise_seed: int | None, scene_seed: int) -> int:
    """The seed an episode's noise starts from: the fixed one, or (None) the scene's own."""
    return scene_seed if noise_seed is None else noise_seed


def add_noise_seed_argument(parser: argparse._ActionsContainer) -> None:  # a parser or a group
    """The evaluation commands' ``--noise-seed`` (default: each scene's own seed)."""
    parser.add_argument(
        "--noise-seed",
        type=noise_seed_arg,
        default=None,
        help="seed of the learned policy's noise at each episode's start: 'episode' (the "
        "default) seeds each with its scene seed, as cueflow demo does; an integer gives every "
        "episode the same noise sequence (0: how the tables before docs/results/noise_seed.md "
        "were made)",
    )


def add_chunk_samples_argument(parser: argparse._ActionsContainer, default: int = 1) -> None:
    """``--chunk-samples K`` (default 1) of every command that samples a learned policy."""
    parser.add_argument(
        "--chunk-samples",
        type=chunk_samples_arg,
        default=default,
        metavar="K",
        help="noise draws per chunk, integrated as one batch; the chunk is their mean (1: one "
        "draw; see docs/results/chunk_samples.md)",
    )
