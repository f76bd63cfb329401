"""The image-swap test: the arithmetic of "follows the image vs the state", and a run on the
shipped base."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt.eval.cli import eval_main
from cueflow_rt.eval.image_swap import (
    FIRST_FRAME,
    LATE_REACH,
    Probe,
    held_out_seeds,
    summarize,
    swap_pair,
)
from cueflow_rt.sim.corpora import SEED_BASE, TRAINING_SEED_SPAN, is_training_seed

ROOT = Path(__file__).resolve().parents[1]


def _probe(seed: int, handle: tuple[float, float, float], marker: int) -> Probe:
    images = np.full((2, 3, 8, 8), marker, dtype=np.uint8)
    return Probe(seed, "black", {"black": np.array(handle)}, images, np.zeros(7, np.float32), 5)


class _Follower:
    """Goes where the image's handle is (marker pixel -> handle), or where the state says."""

    def __init__(self, handles: dict[int, npt.NDArray[np.float64]], use_image: bool) -> None:
        self.handles, self.use_image = handles, use_image
        self.state_handle = handles[1]

    def grasp(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32], word: str
    ) -> npt.NDArray[np.float64]:
        return self.handles[int(images[0, 0, 0, 0])] if self.use_image else self.state_handle


def test_follow_is_one_for_an_image_follower_and_zero_for_a_state_follower() -> None:
    a = _probe(1, (0.4, 0.0, 0.05), marker=1)
    b = _probe(2, (0.4, 0.2, 0.05), marker=2)
    handles = {1: a.handles["black"], 2: b.handles["black"]}
    looks = swap_pair(_Follower(handles, use_image=True), a, b, LATE_REACH)
    ignores = swap_pair(_Follower(handles, use_image=False), a, b, LATE_REACH)
    assert looks is not None and ignores is not None
    assert looks.follow == pytest.approx(1.0) and looks.to_image_handle_m == pytest.approx(0.0)
    assert ignores.follow == pytest.approx(0.0) and ignores.to_state_handle_m == pytest.approx(0.0)
    assert looks.separation_m == pytest.approx(0.2)
    summary = summarize([looks, ignores])
    assert summary[LATE_REACH].pairs == 2
    assert summary[LATE_REACH].share_following_image == pytest.approx(0.5)
    assert summary[LATE_REACH].median_separation_cm == pytest.approx(20.0)
    assert np.isnan(summary[FIRST_FRAME].median_follow) and summary[FIRST_FRAME].pairs == 0
    figures = summary[LATE_REACH].to_json()
    assert list(figures)[:3] == ["pairs", "median_follow", "share_following_image"]
    assert figures["pairs"] == 2.0 and isinstance(figures["pairs"], float)


def test_a_pair_without_the_named_bag_in_the_image_is_skipped() -> None:
    a = _probe(1, (0.4, 0.0, 0.05), marker=1)
    b = Probe(2, "plastic", {"plastic": np.zeros(3)}, a.images, a.state, 5)
    assert swap_pair(_Follower({1: np.zeros(3)}, True), a, b, FIRST_FRAME) is None


def test_held_out_seeds_skip_the_training_spans() -> None:
    first = SEED_BASE["pretrain"] - 2
    seeds = held_out_seeds(first, 4)
    assert seeds[:2] == [first, first + 1]
    assert not any(is_training_seed(s) for s in seeds)
    assert seeds[2] >= SEED_BASE["finetune"] + TRAINING_SEED_SPAN


def test_image_swap_command_on_the_shipped_base(tmp_path: Path) -> None:
    out = tmp_path / "swap"
    argv = ["--test", "image-swap", "--base", str(ROOT / "checkpoints" / "base")]
    code = eval_main([*argv, "--episodes", "1", "--out", str(out), "--no-progress"])
    assert code == 0
    text = (out / "image_swap.md").read_text()
    assert "12 steps before the close" in text and "first frame" in text
