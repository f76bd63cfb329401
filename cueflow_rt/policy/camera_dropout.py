"""Training-time dropout of the third-person camera: ``cueflow train base --third-person-dropout
P``.

Why: late in the reach the base follows its joint state and the third-person view, and the wrist
view, the one camera where 3 cm at the handle is 9-10 pixels and the one a moved robot base does
not move, adds little that those two do not already say. For a fraction P of the samples every
token of the third-person camera is masked out of the prefix's attention (the key mask the
adapter's visual-token masking uses), so those samples must be acted on from the wrist view, the
state and the instruction. Serving always keeps every camera. Draws come from the training
loop's generator, so a resumed run draws the same.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError

THIRD_PERSON = 0  # the camera order of BaseConfig.num_cameras: third-person, wrist


def check_third_person_dropout(prob: float) -> None:
    """AugmentConfigError unless ``prob`` is a probability below 1 (at 1 the base would never
    see the camera it is served with)."""
    if not (math.isfinite(prob) and 0.0 <= prob < 1.0):
        raise AugmentConfigError(f"--third-person-dropout is a probability in [0, 1), got {prob}")


def dropped_third_person(
    batch: Batch, prob: float, tokens_per_camera: int, generator: torch.Generator
) -> Batch:
    """The batch with each sample's third-person tokens masked with probability ``prob``
    (``Batch.visual_keep``, the other cameras kept); the same batch, and no draws, at 0."""
    if prob == 0.0:
        return batch
    b, cameras = batch.size, int(batch.images.shape[1])
    draw = torch.rand(b, generator=generator, device=generator.device).to(batch.state.device)
    keep = torch.ones(b, cameras, tokens_per_camera, dtype=torch.bool, device=batch.state.device)
    keep[:, THIRD_PERSON] = (draw >= prob)[:, None]
    tokens = keep.flatten(1)
    if batch.visual_keep is not None:
        tokens = tokens & batch.visual_keep.to(tokens.device)
    return replace(batch, visual_keep=tokens)
