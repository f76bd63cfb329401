"""Training-time noise on the base's joint-state input: ``--state-noise SIGMA`` and
``--state-dropout P``.

Why: late in the reach a base trained by behaviour cloning reads where to go from its joint
state and stops looking at the cameras (the image-swap test, ``docs/eval.md``): the state of a
demonstration step predicts the next target almost exactly, the pixels only roughly. Noise on
the state input, with the labels left clean, makes the state a worse predictor of the target,
so that the loss pays for reading the arm and the handle off the images (the copycat problem of
behaviour cloning; Wen et al. 2020 add noise to the history for the same reason).

Each sample's six joint angles get an independent Gaussian offset of std ``SIGMA`` radians; the
gripper opening is left as it is (the jaws' state is not what the shortcut rides on). Draws
come from the training loop's generator, so a resumed run draws the same. Serving never adds
it.

``--state-dropout P`` goes further for a fraction P of the samples: their state token is masked
out of the prefix's attention (``Observation.state_keep``), so those samples must be acted on
from the images and the instruction alone. It is the key mask the image tokens already have,
applied to the one state token.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from cueflow_rt.policy.action_frame import JOINTS
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError


def check_state_noise(sigma: float) -> None:
    """AugmentConfigError unless ``sigma`` is a finite std in radians, below 0.5 (beyond it the
    state says nothing and the base is better trained without it)."""
    if not (math.isfinite(sigma) and 0.0 <= sigma < 0.5):
        raise AugmentConfigError(f"--state-noise is a std in radians in [0, 0.5), got {sigma}")


def check_state_dropout(prob: float) -> None:
    """AugmentConfigError unless ``prob`` is a probability below 1 (at 1 the base would never
    see the state it is served with)."""
    if not (math.isfinite(prob) and 0.0 <= prob < 1.0):
        raise AugmentConfigError(f"--state-dropout is a probability in [0, 1), got {prob}")


def dropped_state(batch: Batch, prob: float, generator: torch.Generator) -> Batch:
    """The batch with each sample's state token kept with probability ``1 - prob``
    (``Batch.state_keep``); the same batch, and no draws, when ``prob`` is 0."""
    if prob == 0.0:
        return batch
    draw = torch.rand(batch.size, generator=generator, device=generator.device)
    return replace(batch, state_keep=(draw >= prob).to(batch.state.device))


def noisy_state(batch: Batch, sigma: float, generator: torch.Generator) -> Batch:
    """The batch with Gaussian noise of std ``sigma`` (rad) on each sample's joint angles; the
    same batch, and no draws from the generator, when ``sigma`` is 0."""
    if sigma == 0.0:
        return batch
    state = batch.state
    joints = min(JOINTS, int(state.shape[-1]))
    shape = (int(state.shape[0]), joints)
    # Drawn where the generator lives (a CUDA run's generator is on the GPU), as augment.py does.
    noise = torch.randn(shape, generator=generator, device=generator.device).to(state.device)
    noisy = state.clone()
    noisy[:, :joints] += sigma * noise
    return replace(batch, state=noisy)
