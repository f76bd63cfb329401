"""A small synthetic dataset with the ``FlowSample`` layout, for tests and smoke runs.

Each episode puts a bright square (the target) at a random patch of the third-person image and
the cue on it; the actions move the joints linearly from the state toward a configuration that
is a fixed function of the target's patch, and the gripper closes at the end. Frames of one
episode share the cue (as grounded cues do), so it exercises the same-episode masking too. It is
learnable but is no stand-in for the simulator's corpora.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from torch.utils.data import Dataset

from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.data import FlowSample

COLOURS = ("red", "black", "brown", "blue")


class SyntheticFlowDataset(Dataset[FlowSample]):
    def __init__(
        self, config: BaseConfig, episodes: int = 8, frames_per_episode: int = 4, seed: int = 0
    ) -> None:
        self.config = config
        self.frames = frames_per_episode
        rng = np.random.default_rng(seed)
        rows, cols = config.cue_grid
        margin = 2 if min(rows, cols) > 4 else 0
        self.targets = np.stack(
            [
                rng.integers(margin, rows - margin, episodes),
                rng.integers(margin, cols - margin, episodes),
            ],
            axis=1,
        )
        self.colours = [COLOURS[int(i)] for i in rng.integers(0, len(COLOURS), episodes)]
        self.start_states = rng.uniform(-0.5, 0.5, (episodes, config.state_dim)).astype(np.float32)

    def __len__(self) -> int:
        return len(self.targets) * self.frames

    def __getitem__(self, index: int) -> FlowSample:
        c = self.config
        episode, frame = divmod(int(index), self.frames)
        r, col = (int(x) for x in self.targets[episode])
        rows, cols = c.cue_grid
        goal = np.zeros(c.action_dim, dtype=np.float32)
        goal[:6] = np.array([r / rows, col / cols, r * col / (rows * cols), 0.3, -0.2, 0.1]) * 2 - 1
        goal[6] = 0.0
        progress = frame / max(1, self.frames)
        state = self.start_states[episode] + progress * (
            goal[: c.state_dim] - self.start_states[episode]
        )
        steps = (np.arange(1, c.horizon + 1, dtype=np.float32) / c.horizon)[:, None]
        actions = state[None, : c.action_dim] + steps * (goal - state[: c.action_dim])[None, :]
        images = np.full((c.num_cameras, 3, c.image_size, c.image_size), 40, dtype=np.uint8)
        p = c.cue_patch
        images[0, :, r * p : (r + 1) * p, col * p : (col + 1) * p] = 230
        images[1:, 1] = np.uint8(80 + 100 * progress)
        rr, cc = np.mgrid[0:rows, 0:cols]
        cue = np.exp(-((rr - r) ** 2 + (cc - col) ** 2) / 2.0).astype(np.float32)
        return FlowSample(
            images=images,
            state=state.astype(np.float32),
            instruction=f"pick up the {self.colours[episode]} bag and put it into the box",
            actions=actions.astype(np.float32),
            cue=cue,
            episode=episode,
            deploy_instruction="pick up the bag and put it into the box",
        )


class TwoTargetDataset(Dataset[FlowSample]):
    """Two identical squares in the third-person image and a generic instruction: only the cue
    says which one the actions go to, so a base trained on it can only average the two, and an
    adapter that follows the cue can do better. A check of the whole steering path, not a
    benchmark; the simulator's counterfactual corpora are the real test."""

    def __init__(
        self, config: BaseConfig, episodes: int = 32, frames_per_episode: int = 4, seed: int = 0
    ) -> None:
        self.config = config
        self.frames = frames_per_episode
        rng = np.random.default_rng(seed)
        rows, cols = config.cue_grid
        self.positions = np.stack(
            [rng.integers(0, rows, (episodes, 2)), rng.integers(0, cols, (episodes, 2))], axis=-1
        )  # (episodes, object, (row, col))
        self.target = rng.integers(0, 2, episodes)
        self.start_states = rng.uniform(-0.5, 0.5, (episodes, config.state_dim)).astype(np.float32)

    def __len__(self) -> int:
        return len(self.target) * self.frames

    def cue_for(self, episode: int, which: int) -> npt.NDArray[np.float32]:
        rows, cols = self.config.cue_grid
        r, c = (int(x) for x in self.positions[episode, which])
        rr, cc = np.mgrid[0:rows, 0:cols]
        cue: npt.NDArray[np.float32] = np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / 2.0).astype(
            np.float32
        )
        return cue

    def __getitem__(self, index: int) -> FlowSample:
        c = self.config
        episode, frame = divmod(int(index), self.frames)
        which = int(self.target[episode])
        rows, cols = c.cue_grid
        r, col = (int(x) for x in self.positions[episode, which])
        goal = np.zeros(c.action_dim, dtype=np.float32)
        goal[:3] = (2 * r / rows - 1, 2 * col / cols - 1, 0.5)
        progress = frame / self.frames
        start = self.start_states[episode]
        state = start + progress * (goal[: c.state_dim] - start)
        steps = (np.arange(1, c.horizon + 1, dtype=np.float32) / c.horizon)[:, None]
        actions = state[None, : c.action_dim] + steps * (goal - state[: c.action_dim])[None, :]
        images = np.full((c.num_cameras, 3, c.image_size, c.image_size), 40, dtype=np.uint8)
        p = c.cue_patch
        for rr, cc in self.positions[episode]:
            images[0, :, rr * p : (rr + 1) * p, cc * p : (cc + 1) * p] = 230
        generic = "pick up the bag and put it into the box"
        return FlowSample(
            images=images,
            state=state.astype(np.float32),
            instruction=generic,
            actions=actions.astype(np.float32),
            cue=self.cue_for(episode, which),
            episode=episode,
            deploy_instruction=generic,
        )
