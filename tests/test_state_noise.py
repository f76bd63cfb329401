"""Noise on the base's joint-state input in training (``--state-noise``): only the joints move,
by the asked std, drawn from the loop's generator, and the trainer uses it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.policy.state_noise import JOINTS, check_state_noise, noisy_state
from cueflow_rt.policy.train import BaseTrainConfig, train_base_main, training_batch

TINY_RUN = ["--dataset", "synthetic:3", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1"]


def _batch(size: int = 4) -> Batch:
    return Batch(
        images=torch.randint(0, 256, (size, 2, 3, 16, 16), dtype=torch.uint8),
        state=torch.randn(size, 7),
        actions=torch.randn(size, 8, 7),
        cue=torch.rand(size, 4, 4),
        episode=torch.arange(size),
        instructions=("a",) * size,
        deploy_instructions=(None,) * size,
    )


def _generator(seed: int = 0) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def test_no_noise_is_the_same_batch_and_no_draw() -> None:
    batch, g = _batch(), _generator()
    before = g.get_state()
    assert noisy_state(batch, 0.0, g) is batch
    assert training_batch(batch, BaseTrainConfig(), g) is batch
    assert torch.equal(g.get_state(), before)


def test_noise_moves_the_joints_by_the_asked_std_and_leaves_the_rest() -> None:
    batch = _batch(4000)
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
    batch = _batch()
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


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    return load_base(directory).state_dict()


def test_the_trainer_trains_on_the_noisy_state(tmp_path: Path) -> None:
    runs = {"plain": [], "zero": ["--state-noise", "0"], "noisy": ["--state-noise", "0.2"]}
    for name, extra in runs.items():
        argv = [*TINY_RUN, "--tiny", "--seed", "0", "--out", str(tmp_path / name), *extra]
        assert train_base_main(argv) == 0
    plain, zero, noisy = (_weights(tmp_path / name) for name in runs)
    assert all(torch.equal(plain[k], zero[k]) for k in plain)  # 0 is the plain run
    assert any(not torch.equal(plain[k], noisy[k]) for k in plain)
