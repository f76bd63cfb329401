"""Configuration of the cue adapter (architecture only; loss weights live in the training
config)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from cueflow_rt.policy.protocol import PolicySpec

ModulationForm = Literal["per_dim", "per_position"]
# The cue formats of ``cueflow_rt.grounding.cue.CueFormat`` (not imported: it needs OpenCV).
CUE_FORMATS = ("gaussian", "binary", "bbox")


@dataclass(frozen=True)
class AdapterConfig:
    feature_dim: int  # F of the base's action-expert feature
    action_dim: int  # D of the base's (normalized) action space
    horizon: int  # H
    cue_grid: tuple[int, int] = (16, 16)
    # "per_dim": gamma, beta (B, D), broadcast over the chunk (the paper's form).
    # "per_position": (B, H, D). The feasibility study favoured per-position (47-63 % vs 12 %)
    # with an MLP expert; the default stays the paper's form until our evaluation picks one.
    modulation: ModulationForm = "per_dim"
    cue_hidden: int = 96
    cue_frequencies: int = 4  # Fourier features of the cue's centroid: periods 2 .. 1/4 grid
    cue_dim: int = 64  # width of E(h)
    film_hidden: int = 64
    time_embed_dim: int = 32
    proj_hidden: int = 64
    proj_dim: int = 32  # the contrastive space of z_c, z_a, z_res
    # The cue format it was trained on (the training set's ``cue_format``); System 2 grounds
    # its cues in this format. A config saved before the field existed means gaussian.
    cue_format: str = "gaussian"

    def __post_init__(self) -> None:
        if self.modulation not in ("per_dim", "per_position"):
            raise ValueError(f"unknown modulation form {self.modulation!r}")
        if self.cue_format not in CUE_FORMATS:
            raise ValueError(f"unknown cue format {self.cue_format!r}: one of {CUE_FORMATS}")
        if any(n < 2 for n in self.cue_grid):
            raise ValueError("the cue grid needs at least 2 x 2 patches")

    @staticmethod
    def for_policy(
        spec: PolicySpec,
        cue_grid: tuple[int, int],
        modulation: ModulationForm = "per_dim",
        cue_format: str = "gaussian",
    ) -> AdapterConfig:
        return AdapterConfig(
            feature_dim=spec.feature_dim,
            action_dim=spec.action_dim,
            horizon=spec.horizon,
            cue_grid=cue_grid,
            modulation=modulation,
            cue_format=cue_format,
        )
