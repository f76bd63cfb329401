"""Several independently trained pairs asked for one chunk; the chunk is the mean of theirs.

The mean of K noise draws of one pair lowers the sampling variance of its chunk
(``ChunkPredictor(samples=K)``). Pairs trained from different seeds also differ in their
weights, and a second seed of one recipe moves a setting's success by as much as any recipe
change measured (docs/results/precision.md). Averaging the members' chunks lowers that variance
too. Every member sees the same observation and the same cue, so they must agree on what the
policy sees: the cameras' transforms, the cue grid and format, the chunk's shape.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.policy.config import CAMERA_NAMES, BaseConfig
from cueflow_rt.steer.adapter import CueAdapter, cue_config_for
from cueflow_rt.steer.predictor import ChunkPredictor, ImageLayout, ServedBase

# Apart from one another, so that no two members start a chunk from the same noise.
MEMBER_SEED_STRIDE = 1_000_003
# Any frame size does to compare the members' views; this is the third-person camera's.
_PROBE_FRAME = (1280, 720)


class EnsembleError(CueflowError, ValueError):
    """Members that cannot be averaged: none, steered and unsteered together, or members that
    see the images, the cue or the chunk differently."""


class EnsemblePredictor:
    """A ``ChunkPredictor``'s interface over several members; :meth:`predict` returns the mean
    of their chunks in raw units. The first member answers for the views (``base.config``)
    and for the cue (``adapter``)."""

    def __init__(self, members: Sequence[ChunkPredictor]) -> None:
        check_members(members)
        self.members = list(members)
        self.seed = members[0].seed

    @property
    def base(self) -> ServedBase:
        return self.members[0].base

    @property
    def adapter(self) -> CueAdapter | None:
        return self.members[0].adapter

    @property
    def seed(self) -> int:
        return self._seed

    @seed.setter
    def seed(self, value: int) -> None:
        self._seed = value
        for i, member in enumerate(self.members):
            member.seed = value + i * MEMBER_SEED_STRIDE

    def reset(self) -> None:
        for member in self.members:
            member.reset()

    def predict(
        self,
        images: npt.ArrayLike,
        state: npt.ArrayLike,
        instruction: str,
        cue: npt.ArrayLike | None = None,
        *,
        layout: ImageLayout = "chw",
        strength: float | None = None,
        rtc_mask: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.float32]:
        """As ``ChunkPredictor.predict``: (H, action_dim) float32 in raw units."""
        chunks = [
            m.predict(images, state, instruction, cue, layout=layout, strength=strength,
                      rtc_mask=rtc_mask)
            for m in self.members
        ]  # fmt: skip
        return np.asarray(np.mean(chunks, axis=0), dtype=np.float32)


def check_members(members: Sequence[ChunkPredictor]) -> None:
    """EnsembleError unless every member can take the first one's inputs."""
    if not members:
        raise EnsembleError("an ensemble needs at least one member")
    first = members[0]
    for i, member in enumerate(members[1:], start=1):
        if (member.adapter is None) != (first.adapter is None):
            raise EnsembleError(f"member {i} is {_steering(member)}, member 0 {_steering(first)}")
        if _chunk_shape(member) != _chunk_shape(first):
            raise EnsembleError(
                f"member {i}'s chunks are {_chunk_shape(member)} (horizon, dims), "
                f"member 0's {_chunk_shape(first)}"
            )
        if _views(member) != _views(first):
            raise EnsembleError(f"member {i} sees the cameras through other transforms")
        if first.adapter is not None and member.adapter is not None:
            if member.adapter.config.cue_grid != first.adapter.config.cue_grid:
                raise EnsembleError(f"member {i} takes a cue on another grid")
            if cue_config_for(member.adapter) != cue_config_for(first.adapter):
                raise EnsembleError(f"member {i} takes another cue format")


def _steering(member: ChunkPredictor) -> str:
    return "unsteered" if member.adapter is None else "steered"


def _chunk_shape(member: ChunkPredictor) -> tuple[int, int]:
    spec = member.base.spec
    return spec.horizon, spec.real_action_dim


def _views(member: ChunkPredictor) -> tuple[object, ...]:
    config = member.base.config
    if not isinstance(config, BaseConfig):
        return (config,)
    width, height = _PROBE_FRAME
    cameras = CAMERA_NAMES[: config.num_cameras]
    return tuple(config.image_transform(width, height, camera) for camera in cameras)
