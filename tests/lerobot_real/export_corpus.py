"""A small demonstration corpus for the export tests (two cameras, three episodes)."""

from __future__ import annotations

import numpy as np

from cueflow_rt.sim.record import Demonstration
from cueflow_rt.sim.rules import Outcome

LENGTHS = (5, 3, 4)
TASKS = ("give me the red bag", "give me the blue bag", "give me the red bag")
CAMERAS = ("observation.images.third_person", "observation.images.wrist")
FPS = 15


def demo(seed: int, n: int, instruction: str) -> Demonstration:
    rng = np.random.default_rng(seed)
    cue = np.zeros((16, 16), np.float32)
    cue[seed, 3] = 1.0
    return Demonstration(
        images=rng.integers(0, 256, (n, 2, 3, 64, 64), dtype=np.uint8),
        state=rng.normal(size=(n, 7)).astype(np.float32),
        action=rng.normal(size=(n, 7)).astype(np.float32),
        target_mask=rng.random((24, 40)) > 0.5,
        cue=cue,
        instruction=instruction,
        deploy_instruction="give me the bag",
        outcome=Outcome.SUCCESS,
    )
