"""A trained adapter follows the cue where the base cannot know the target (two identical
objects, a generic instruction): the whole path - base training, frozen-base adapter training
with the paper's losses, steered Rust sampling - does what it is for."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cueflow_rt.policy import WordTokenizer, collate_samples, tiny_base_config
from cueflow_rt.policy.loop import LoopConfig
from cueflow_rt.policy.synthetic import TwoTargetDataset
from cueflow_rt.policy.train import BaseTrainConfig, train_base
from cueflow_rt.steer import AdapterConfig, SteeredSampler
from cueflow_rt.steer.train import AdapterTrainConfig, train_adapter

torch.set_num_threads(1)


@pytest.mark.slow
def test_trained_adapter_steers_toward_the_cued_object(tmp_path: Path) -> None:
    cfg = tiny_base_config()
    train = TwoTargetDataset(cfg, episodes=64)
    test = TwoTargetDataset(cfg, episodes=16, frames_per_episode=1, seed=99)
    loop = LoopConfig(steps=150, batch_size=32, lr=2e-3, warmup_steps=20, save_every=10**6)
    base = train_base(train, cfg, BaseTrainConfig(loop=loop), tmp_path / "base")
    adapter_loop = LoopConfig(steps=300, batch_size=16, lr=4e-3, warmup_steps=20, save_every=10**6)
    tok = WordTokenizer(cfg.vocab, cfg.max_tokens)
    adapter = train_adapter(
        train,
        base,
        tok,
        AdapterConfig.for_policy(base.spec, cfg.cue_grid),
        AdapterTrainConfig(loop=adapter_loop),
        tmp_path / "adapter",
        num_visual_tokens=cfg.num_visual_tokens,
    )
    batch = collate_samples([test[i] for i in range(16)])
    obs = batch.observation(tok)
    other = torch.from_numpy(
        np.stack([test.cue_for(e, 1 - int(test.target[e])) for e in range(16)])
    )
    noise = torch.randn(16, cfg.horizon, 7, generator=torch.Generator().manual_seed(0))

    def goal_error(sampler: SteeredSampler, cue: torch.Tensor | None) -> float:
        actions = base.unnormalize_actions(sampler.sample(obs, cue, noise))
        return float((actions[:, -1, :3] - batch.actions[:, -1, :3]).square().sum(-1).mean())

    frozen = goal_error(SteeredSampler(base, None), None)  # type: ignore[arg-type]
    steered = goal_error(SteeredSampler(base, adapter), batch.cue)  # type: ignore[arg-type]
    misled = goal_error(SteeredSampler(base, adapter), other)  # type: ignore[arg-type]
    assert steered < 0.5 * frozen  # the cue resolves what the base could only average
    assert misled > 2 * steered  # and it is the cue, not the scene, that does it
