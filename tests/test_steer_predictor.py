"""The chunk predictor: checkpoints in, raw-unit chunks out, seeded noise, identity adapter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt.policy import CueflowVLA, save_base, tiny_base_config
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import AdapterConfig, CueAdapter, save_adapter
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)


def test_predictor_from_checkpoints(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg)
    base.set_normalization(
        torch.full((7,), 0.5), torch.full((7,), 2.0), torch.zeros(7), torch.ones(7)
    )
    save_base(tmp_path / "base", base)
    save_adapter(
        tmp_path / "adapter", CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid))
    )
    sample = SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]
    frozen = ChunkPredictor.from_checkpoints(tmp_path / "base")
    steered = ChunkPredictor.from_checkpoints(tmp_path / "base", tmp_path / "adapter")
    args = (sample["images"], sample["state"], sample["instruction"])
    a = frozen.predict(*args)
    assert a.shape == (cfg.horizon, 7) and a.dtype == np.float32
    # Zero-initialized adapter: the same chunk, bit for bit, whatever the strength.
    assert np.array_equal(steered.predict(*args, sample["cue"], strength=0.5), a)
    # Fresh noise per chunk, repeated after reset; HWC input is the same image.
    b = frozen.predict(*args)
    assert not np.array_equal(a, b)
    frozen.reset()
    hwc = np.ascontiguousarray(np.transpose(sample["images"], (0, 2, 3, 1)))
    assert np.array_equal(frozen.predict(hwc, *args[1:], layout="hwc"), a)
    # Raw units: the sampler's normalized chunk from the same noise, times std 2 plus mean 0.5.
    from cueflow_rt.policy import WordTokenizer, collate_samples
    from cueflow_rt.steer import SteeredSampler

    batch = collate_samples([sample])
    obs = batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))
    noise = torch.randn(1, cfg.horizon, 7, generator=torch.Generator().manual_seed(0))
    normalized = SteeredSampler(frozen.base, None).sample(obs, None, noise)  # type: ignore[arg-type]
    np.testing.assert_allclose(a, (normalized[0] * 2.0 + 0.5).numpy(), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="cue"):
        steered.predict(*args)
    with pytest.raises(ValueError, match="images"):
        frozen.predict(sample["images"][:1], *args[1:])


def test_the_flow_step_count_is_the_one_served_and_declared() -> None:
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.service import CueSteeredPolicy

    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg)
    steps = {"n": 0}
    original = base.step

    def counted(*args: Any, **kwargs: Any) -> Any:
        steps["n"] += 1
        return original(*args, **kwargs)

    base.step = counted  # type: ignore[method-assign]
    sample = SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]
    args = (sample["images"], sample["state"], sample["instruction"])
    for asked, expected in ((None, cfg.num_steps), (3, 3), (1, 1)):
        predictor = ChunkPredictor(base, num_steps=asked)
        steps["n"] = 0
        assert predictor.predict(*args).shape == (cfg.horizon, 7)
        assert steps["n"] == expected
        declared = CueSteeredPolicy(predictor, OfflineBackend()).action_spec.extras
        assert declared["flow_steps"] == expected
    with pytest.raises(ValueError, match="at least 1"):
        ChunkPredictor(base, num_steps=0)


def test_the_noise_scale_scales_the_starting_noise_and_zero_makes_chunks_repeat(
    tmp_path: Path,
) -> None:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    save_base(tmp_path / "base", CueflowVLA(cfg))
    sample = SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]
    args = (sample["images"], sample["state"], sample["instruction"])
    prior = ChunkPredictor.from_checkpoints(tmp_path / "base", seed=3)
    half = ChunkPredictor.from_checkpoints(tmp_path / "base", seed=3, noise_scale=0.5)
    assert torch.equal(half.next_noise(), 0.5 * prior.next_noise())
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.service import CueSteeredPolicy

    assert CueSteeredPolicy(half, OfflineBackend()).action_spec.extras["noise_scale"] == 0.5
    cold = ChunkPredictor.from_checkpoints(tmp_path / "base", seed=3, noise_scale=0.0)
    other_seed = ChunkPredictor.from_checkpoints(tmp_path / "base", seed=4, noise_scale=0.0)
    first = cold.predict(*args)
    assert np.array_equal(cold.predict(*args), first)  # no noise: the chunk of the observation
    assert np.array_equal(other_seed.predict(*args), first)
    prior.reset()
    assert not np.array_equal(prior.predict(*args), first)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise_scale"):
            ChunkPredictor.from_checkpoints(tmp_path / "base", noise_scale=bad)
