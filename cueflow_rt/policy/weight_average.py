"""An exponential moving average of the trained weights (``--ema DECAY`` on both trainers).

Diffusion Policy and most flow-matching VLAs serve the average of the last few hundred updates
rather than the last update: the average sits nearer the centre of the loss basin that a
small-batch optimizer keeps circling, which matters most where the policy must be precise.

The checkpoint's weights are the average (what a server loads); the train state keeps the
optimizer's own weights, so a resumed run continues exactly where it stopped. The rate ramps
up as ``(1 + n) / (10 + n)`` before reaching ``decay``, so the first updates of a fine-tuning
run are not held back by the initial weights.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch

from cueflow_rt.policy.errors import PolicyInputError

ONLINE_WEIGHTS = "online_weights"  # the train state's key for the optimizer's own weights


class WeightAverageError(PolicyInputError):
    """A decay outside [0, 1), or a run resumed with an average from a train state without one
    (or the other way round): the checkpoint's weights would be read as the wrong set."""


def check_decay(decay: float) -> None:
    if not 0.0 <= decay < 1.0:
        raise WeightAverageError(f"--ema {decay}: a decay in [0, 1) (0: no average)")


class WeightAverage:
    """The shadow copy of ``params``, updated after each optimizer step."""

    def __init__(self, params: Sequence[torch.nn.Parameter], decay: float) -> None:
        check_decay(decay)
        self.params, self.decay = list(params), decay
        self.shadow = self.online()

    def rate(self, updates: int) -> float:
        """The weight kept of the old average after ``updates`` optimizer steps."""
        return min(self.decay, (1.0 + updates) / (10.0 + updates))

    @torch.no_grad()
    def update(self, updates: int) -> None:
        keep = self.rate(updates)
        for average, param in zip(self.shadow, self.params, strict=True):
            average.lerp_(param.detach(), 1.0 - keep)

    def online(self) -> list[torch.Tensor]:
        return [p.detach().clone() for p in self.params]

    def resume(self, online: Sequence[torch.Tensor]) -> None:
        """The parameters hold the checkpoint's weights (the average) when a run resumes: they
        become the shadow, and the optimizer's own weights go back into the parameters."""
        if len(online) != len(self.params):
            raise WeightAverageError(
                f"the train state holds {len(online)} online tensors for {len(self.params)} "
                "parameters"
            )
        self.shadow = self.online()
        self._set_params(online)

    @contextmanager
    def applied(self) -> Iterator[None]:
        """The parameters hold the average inside the block (to save it), their own after."""
        online = self.online()
        self.copy_into_params()
        try:
            yield
        finally:
            self._set_params(online)

    def copy_into_params(self) -> None:
        self._set_params(self.shadow)

    @torch.no_grad()
    def _set_params(self, values: Sequence[torch.Tensor]) -> None:
        for param, value in zip(self.params, values, strict=True):
            param.copy_(value.to(param.device))


def check_resumable(average: WeightAverage | None, state: dict[str, object]) -> None:
    """Refuse to resume a run whose train state disagrees with ``--ema`` about what the
    checkpoint's weights are."""
    if (average is not None) != (ONLINE_WEIGHTS in state):
        had = "with" if ONLINE_WEIGHTS in state else "without"
        raise WeightAverageError(
            f"the run was started {had} a weight average; resume it with the same --ema "
            "(or start over with --no-resume)"
        )
