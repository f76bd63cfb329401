"""Dropout of the third-person camera in the base's training (``--third-person-dropout``): only
that camera's tokens are masked, in the asked share of rows, drawn from the loop's generator;
a masked view does not reach the actions, and the trainer uses and checks the option."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tiny_runs import TINY_RUN, random_batch, tiny_base_weights

from cueflow_rt.policy.camera_dropout import check_third_person_dropout, dropped_third_person
from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseTrainConfig, train_base_main, training_batch


def _generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_no_dropout_is_the_same_batch_and_no_draw() -> None:
    batch, g = random_batch(), _generator()
    before = g.get_state()
    assert dropped_third_person(batch, 0.0, 4, g) is batch
    assert training_batch(batch, BaseTrainConfig(), g) is batch
    assert torch.equal(g.get_state(), before)


def test_dropout_masks_the_third_person_tokens_of_the_asked_share_of_rows() -> None:
    batch = random_batch(4000)
    out = dropped_third_person(batch, 0.3, 4, _generator(3))
    assert out.visual_keep is not None and out.visual_keep.shape == (4000, 8)
    keep = out.visual_keep.view(4000, 2, 4)
    assert keep[:, 1].all()  # the wrist view is never masked
    rows = ~keep[:, 0].all(dim=1)
    assert torch.equal(rows, ~keep[:, 0].any(dim=1))  # a row masks the whole camera or nothing
    assert abs(float(rows.float().mean()) - 0.3) < 0.03
    assert torch.equal(out.images, batch.images) and out.actions is batch.actions
    again = training_batch(batch, BaseTrainConfig(third_person_dropout=0.3), _generator(3), 4)
    assert again.visual_keep is not None and torch.equal(again.visual_keep, out.visual_keep)
    with pytest.raises(AugmentConfigError, match="tokens per camera"):
        training_batch(batch, BaseTrainConfig(third_person_dropout=0.3), _generator(3))


def test_a_masked_third_person_view_does_not_reach_the_actions(tmp_path: Path) -> None:
    assert train_base_main([*TINY_RUN, "--tiny", "--out", str(tmp_path / "b")]) == 0
    model: CueflowVLA = load_base(tmp_path / "b")
    c = model.config
    tokenizer = WordTokenizer(c.vocab, c.max_tokens)
    batch = random_batch(2, c.image_size)
    images = batch.images.clone()
    images[:, 0] = 255 - images[:, 0]  # another third-person view in both rows
    other = replace(batch, images=images)
    keep = torch.ones(2, 2, c.image_tokens_per_camera, dtype=torch.bool)
    keep[0, 0] = False  # row 0 masks its third-person view
    x, tau = torch.randn(2, c.horizon, c.action_dim), torch.full((2,), 0.5)
    with torch.no_grad():
        velocity = [
            model.step(model.prefix(replace(b, visual_keep=keep.flatten(1)).observation(tokenizer)),
                       x, tau)[0]
            for b in (batch, other)
        ]  # fmt: skip
    assert torch.allclose(velocity[0][0], velocity[1][0])  # masked: the view changes nothing
    assert not torch.allclose(velocity[0][1], velocity[1][1])  # kept: the change shows


@pytest.mark.parametrize("prob", [-0.1, 1.0, 2.0, math.nan])
def test_an_out_of_range_dropout_is_refused(prob: float) -> None:
    with pytest.raises(AugmentConfigError, match="--third-person-dropout"):
        check_third_person_dropout(prob)


def test_the_trainer_drops_the_view_and_refuses_a_bad_probability(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = [*TINY_RUN, "--tiny", "--out", str(tmp_path / "bad"), "--third-person-dropout", "1"]
    assert train_base_main(bad) == 2
    assert "--third-person-dropout" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    runs = {"plain": [], "zero": ["--third-person-dropout", "0"],
            "dropped": ["--third-person-dropout", "0.5"]}  # fmt: skip
    plain, zero, dropped = tiny_base_weights(tmp_path, runs).values()
    assert all(torch.equal(plain[k], zero[k]) for k in plain)
    assert any(not torch.equal(plain[k], dropped[k]) for k in plain)
