"""Command-line value types shared by the evaluation commands (kept free of torch, so that
``--help`` answers at once)."""

from __future__ import annotations

import argparse
import math


def noise_scale_arg(text: str) -> float:
    """The argparse type of ``--noise-scale``: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value
