"""The scale of the Gaussian noise a flow policy's chunk is integrated from, checked once for
every entry point (the predictor, `cueflow serve`, `cueflow demo`, the evaluation commands),
and the evaluation commands' seed of that noise. Free of torch, so that a command's ``--help``
and its refusals answer at once."""

from __future__ import annotations

import argparse
import math


def check_noise_scale(noise_scale: float) -> None:
    """ValueError unless the noise's scale is a finite number >= 0."""
    if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
        raise ValueError(f"noise_scale must be a finite number >= 0, got {noise_scale}")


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
