"""The word-swap test: does the chunk follow the colour word of the command?"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.image_swap import FIRST_FRAME, LATE_REACH, Probe
from cueflow_rt.eval.word_swap import (
    EXPERT,
    markdown,
    run_word_swap,
    summarize,
    word_swap,
)
from cueflow_rt.sim.record import Recorder

HANDLES = {"black": np.array([0.3, -0.1, 0.05]), "plastic": np.array([0.4, 0.1, 0.05])}
PROBE = Probe(
    seed=7,
    descriptor="black",
    handles=HANDLES,
    images=np.zeros((2, 3, 8, 8), np.uint8),
    state=np.zeros(7, np.float32),
    step=0,
)


class _Reader:
    """Reaches exactly the handle its word names."""

    def grasp(self, images: object, state: object, word: str) -> npt.NDArray[np.float64]:
        return HANDLES[word].copy()


class _Deaf:
    """Goes to the same point whatever the word."""

    def grasp(self, images: object, state: object, word: str) -> npt.NDArray[np.float64]:
        return np.array([0.35, 0.0, 0.2])


def test_a_model_that_reads_the_word_follows_it_and_a_deaf_one_does_not() -> None:
    reader = word_swap(_Reader(), PROBE, FIRST_FRAME)
    assert reader.follow == 1.0 and reader.own_nearer
    assert reader.shift_m == reader.separation_m > 0.2
    deaf = word_swap(_Deaf(), PROBE, FIRST_FRAME)
    assert deaf.follow == 0.0 and deaf.shift_m == 0.0


def test_summary_and_table() -> None:
    results = [word_swap(_Reader(), PROBE, FIRST_FRAME), word_swap(_Deaf(), PROBE, FIRST_FRAME)]
    row = summarize(results, FIRST_FRAME)
    assert row.scenes == 2 and row.median_follow == 0.5 and row.share_following_word == 0.5
    empty = summarize(results, LATE_REACH)
    assert empty.scenes == 0 and np.isnan(empty.median_follow)
    text = markdown({FIRST_FRAME: row}, "base", 12)
    assert "| base, first frame | 2 | 0.50 | 50 % |" in text


def test_held_out_scenes_give_both_probes_and_the_expert_follows_its_word() -> None:
    profile = load_arm_profile("piper")
    recorder = Recorder(PiperKinematics(profile), profile)
    results = run_word_swap(_Deaf(), recorder, scenes=1, first_seed=20_000, progress=False)
    assert sorted(r.probe for r in results) == sorted([FIRST_FRAME, LATE_REACH, EXPERT])
    assert all(r.follow == 0.0 for r in results if r.probe != EXPERT)
    expert = next(r for r in results if r.probe == EXPERT)
    # One chunk of the expert's plan from rest already heads for the bag it was named.
    assert expert.follow > 0.2 and expert.own_nearer
