"""Noise on the joint-state input in training (``--state-noise``, base and adapter): only the
joints move, by the asked std, drawn from the loop's generator, and the trainers use it. State
dropout (``--state-dropout``): the dropped rows' prefix no longer depends on the state. The
trainer's low-noise flow-time share (``--low-tau-share``) is checked the same way."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tiny_runs import TINY_RUN, random_batch, tiny_base_weights

from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.state_noise import (
    JOINTS,
    check_state_dropout,
    check_state_noise,
    dropped_state,
    noisy_state,
)
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseTrainConfig, train_base_main, training_batch
from cueflow_rt.steer.adapter import load_adapter
from cueflow_rt.steer.train import train_adapter_main


def _generator(seed: int = 0) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def test_no_noise_is_the_same_batch_and_no_draw() -> None:
    batch, g = random_batch(), _generator()
    before = g.get_state()
    assert noisy_state(batch, 0.0, g) is batch
    assert training_batch(batch, BaseTrainConfig(), g) is batch
    assert torch.equal(g.get_state(), before)


def test_noise_moves_the_joints_by_the_asked_std_and_leaves_the_rest() -> None:
    batch = random_batch(4000)
    original = batch.state.clone()
    out = noisy_state(batch, 0.05, _generator(1))
    assert torch.equal(batch.state, original)  # the input batch is not written to
    offset = out.state - original
    assert torch.equal(offset[:, JOINTS:], torch.zeros_like(offset[:, JOINTS:]))  # the gripper
    assert torch.all(offset[:, :JOINTS].std(dim=0).sub(0.05).abs() < 0.005)
    assert torch.all(offset[:, :JOINTS].mean(dim=0).abs() < 0.005)
    assert out.images is batch.images and out.actions is batch.actions  # labels stay clean
    again = noisy_state(batch, 0.05, _generator(1))
    assert torch.equal(again.state, out.state)  # a resumed run draws the same


def test_training_batch_applies_the_configured_noise() -> None:
    batch = random_batch()
    out = training_batch(batch, BaseTrainConfig(state_noise=0.1), _generator())
    assert not torch.equal(out.state[:, :JOINTS], batch.state[:, :JOINTS])


@pytest.mark.parametrize("sigma", [-0.01, 0.5, 2.0, math.nan, math.inf])
def test_an_out_of_range_std_is_refused(sigma: float) -> None:
    with pytest.raises(AugmentConfigError, match="--state-noise"):
        check_state_noise(sigma)


def test_the_trainer_refuses_a_bad_std(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [*TINY_RUN, "--tiny", "--out", str(tmp_path / "b"), "--state-noise", "0.7"]
    assert train_base_main(argv) == 2
    assert "--state-noise" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_the_trainer_trains_on_the_noisy_state(tmp_path: Path) -> None:
    runs = {"plain": [], "zero": ["--state-noise", "0"], "noisy": ["--state-noise", "0.2"]}
    plain, zero, noisy = tiny_base_weights(tmp_path, runs).values()
    assert all(torch.equal(plain[k], zero[k]) for k in plain)  # 0 is the plain run
    assert any(not torch.equal(plain[k], noisy[k]) for k in plain)


# ---- state dropout -----------------------------------------------------------------------------


def test_no_dropout_is_the_same_batch_and_no_draw() -> None:
    batch, g = random_batch(), _generator()
    before = g.get_state()
    assert dropped_state(batch, 0.0, g) is batch
    assert torch.equal(g.get_state(), before)


def test_dropout_masks_the_asked_fraction_of_rows_and_nothing_else() -> None:
    batch = random_batch(4000)
    out = dropped_state(batch, 0.3, _generator(2))
    assert out.state_keep is not None and out.state_keep.dtype == torch.bool
    assert abs(float((~out.state_keep).float().mean()) - 0.3) < 0.03
    assert torch.equal(out.state, batch.state) and out.actions is batch.actions
    again = dropped_state(batch, 0.3, _generator(2))
    assert again.state_keep is not None and torch.equal(again.state_keep, out.state_keep)
    moved = training_batch(batch, BaseTrainConfig(state_dropout=0.3), _generator(2))
    assert moved.state_keep is not None and torch.equal(moved.state_keep, out.state_keep)


def test_a_dropped_state_token_does_not_reach_the_actions(tmp_path: Path) -> None:
    assert train_base_main([*TINY_RUN, "--tiny", "--out", str(tmp_path / "b")]) == 0
    model: CueflowVLA = load_base(tmp_path / "b")
    c = model.config
    tokenizer = WordTokenizer(c.vocab, c.max_tokens)
    batch = replace_state_dims(random_batch(2), c.state_dim, c.num_cameras, c.image_size)
    other = replace(batch, state=batch.state + 1.0)  # every row's state differs
    keep = torch.tensor([False, True])
    x = torch.randn(2, c.horizon, c.action_dim)
    tau = torch.full((2,), 0.5)
    with torch.no_grad():
        velocity = [
            model.step(model.prefix(replace(b, state_keep=keep).observation(tokenizer)), x, tau)[0]
            for b in (batch, other)
        ]
    assert torch.allclose(velocity[0][0], velocity[1][0])  # row 0 masks the state: no change
    assert not torch.allclose(velocity[0][1], velocity[1][1])  # row 1 keeps it: the change shows


def replace_state_dims(batch: Batch, state_dim: int, cameras: int, size: int) -> Batch:
    n = batch.size
    return replace(
        batch,
        images=torch.randint(0, 256, (n, cameras, 3, size, size), dtype=torch.uint8),
        state=torch.randn(n, state_dim),
    )


@pytest.mark.parametrize("prob", [-0.1, 1.0, 1.5, math.nan])
def test_an_out_of_range_dropout_is_refused(prob: float) -> None:
    with pytest.raises(AugmentConfigError, match="--state-dropout"):
        check_state_dropout(prob)


def test_the_trainer_drops_the_state_and_refuses_a_bad_probability(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = [*TINY_RUN, "--tiny", "--out", str(tmp_path / "bad"), "--state-dropout", "1"]
    assert train_base_main(bad) == 2
    assert "--state-dropout" in capsys.readouterr().err
    runs = {"plain": [], "dropped": ["--state-dropout", "0.5"]}
    plain, dropped = tiny_base_weights(tmp_path, runs).values()
    assert any(not torch.equal(plain[k], dropped[k]) for k in plain)


# ---- the adapter ------------------------------------------------------------------------------


def test_the_adapter_trainer_trains_on_the_noisy_state(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = tmp_path / "base"
    assert train_base_main([*TINY_RUN, "--tiny", "--seed", "0", "--out", str(base)]) == 0
    runs = {"plain": [], "zero": ["--state-noise", "0"], "noisy": ["--state-noise", "0.2"]}
    for name, extra in runs.items():
        argv = [*TINY_RUN, "--base", str(base), "--seed", "0", "--out", str(tmp_path / name)]
        assert train_adapter_main([*argv, *extra]) == 0
    plain, zero, noisy = (load_adapter(tmp_path / n).state_dict() for n in runs)
    assert all(torch.equal(plain[k], zero[k]) for k in plain)
    assert any(not torch.equal(plain[k], noisy[k]) for k in plain)
    bad = [*TINY_RUN, "--base", str(base), "--out", str(tmp_path / "bad"), "--state-noise", "-1"]
    assert train_adapter_main(bad) == 2
    assert "--state-noise" in capsys.readouterr().err
    lerobot = [*TINY_RUN, "--base", "lerobot:" + str(base), "--out", str(tmp_path / "lr")]
    assert train_adapter_main([*lerobot, "--state-noise", "0.02"]) == 2
    assert "built-in bases only" in capsys.readouterr().err


def test_the_trainer_draws_low_noise_flow_times_and_refuses_a_bad_share(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = [*TINY_RUN, "--tiny", "--out", str(tmp_path / "bad"), "--low-tau-share", "2"]
    assert train_base_main(bad) == 2
    assert "low-noise share" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    runs = {"plain": [], "zero": ["--low-tau-share", "0"], "low": ["--low-tau-share", "0.5"]}
    plain, zero, low = tiny_base_weights(tmp_path, runs).values()
    assert all(torch.equal(plain[k], zero[k]) for k in plain)
    assert any(not torch.equal(plain[k], low[k]) for k in plain)
