"""Real-time chunking composed with steering: the soft mask, the guidance weight, padding, and
guided sampling (frozen steps pulled to the leftover, no modulation there, both integrators)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cueflow_rt.policy import CueflowVLA, WordTokenizer, collate_samples, tiny_base_config
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import AdapterConfig, CueAdapter, SteeredSampler, SteerOptions
from cueflow_rt.steer.rtc import (
    RtcInputs,
    guidance_weight,
    pad_leftover,
    prefix_weights,
)

torch.set_num_threads(1)


def test_prefix_weights_follow_the_paper() -> None:
    horizon, d, s = 16, 2, 8
    w = prefix_weights(horizon, d, s).double()
    assert torch.all(w[:d] == 1.0) and torch.all(w[horizon - s :] == 0.0)
    for i in range(d, horizon - s):
        c = (horizon - s - i) / (horizon - s - d + 1)
        assert w[i].item() == pytest.approx(c * math.expm1(c) / math.expm1(1.0), rel=1e-6)
    assert torch.all(w[d : horizon - s][1:] < w[d : horizon - s][:-1])  # a decreasing ramp


def test_guidance_weight_in_runtime_time() -> None:
    assert guidance_weight(1.0, 5.0) == 5.0  # pure noise: the clip decides
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0)  # t = 0.5: r2 = 0.5, (1-t)/(t r2) = 2
    # tau = 0.1 (t = 0.9): r2 = 0.01 / 0.82, bound 0.1 / (0.9 r2) = 9.11, clipped to 5 or 10.
    assert guidance_weight(0.1, 5.0) == 5.0
    assert guidance_weight(0.1, 10.0) == pytest.approx(0.1 * 0.82 / (0.9 * 0.01), rel=1e-9)
    assert guidance_weight(0.0, 5.0) == 5.0  # the bound grows without limit at both ends


def test_leftover_is_padded_with_its_last_real_action() -> None:
    real = np.arange(6, dtype=np.float32).reshape(3, 2)
    padded = pad_leftover(real, 5)
    np.testing.assert_array_equal(padded[:3], real)
    np.testing.assert_array_equal(padded[3:], np.repeat(real[-1:], 2, axis=0))
    with pytest.raises(ValueError, match="at least one"):
        pad_leftover(real[:0], 5)


def test_inputs_require_d_le_s_le_h_minus_d() -> None:
    leftover = torch.zeros(1, 8, 7)
    RtcInputs(leftover, delay_steps=2, execution_horizon=4)
    with pytest.raises(ValueError, match="d <= s <= H - d"):
        RtcInputs(leftover, delay_steps=3, execution_horizon=2)
    with pytest.raises(ValueError, match="d <= s <= H - d"):
        RtcInputs(leftover, delay_steps=3, execution_horizon=6)


def samplers() -> tuple[SteeredSampler, SteeredSampler, object, torch.Tensor, int]:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg).eval()
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid, "per_dim")).eval()
    with torch.no_grad():  # a trained-looking head, so steering visibly acts
        adapter.film.out.weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(1))
        adapter.film.out.bias.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(2))
    ds = SyntheticFlowDataset(cfg, episodes=2, frames_per_episode=1)
    batch = collate_samples([ds[i] for i in range(2)])
    obs = batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))
    rust = SteeredSampler(base, adapter, "rust")  # type: ignore[arg-type]
    torch_loop = SteeredSampler(base, adapter, "torch")  # type: ignore[arg-type]
    return rust, torch_loop, obs, batch.cue, cfg.horizon


def test_zero_guidance_is_steering_with_the_frozen_steps_unmodulated() -> None:
    rust, torch_loop, obs, cue, horizon = samplers()
    noise = torch.randn(2, horizon, 7, generator=torch.Generator().manual_seed(3))
    d, s = 2, horizon // 2
    rtc = RtcInputs(torch.zeros(2, horizon, 7), d, s, max_guidance=0.0)
    frozen = torch.ones(horizon)
    frozen[:d] = 0.0
    for sampler in (rust, torch_loop):
        guided = sampler.sample(obs, cue, noise, 10, SteerOptions(), rtc=rtc)  # type: ignore[arg-type]
        steered = sampler.sample(obs, cue, noise, 10, SteerOptions(mask=frozen))  # type: ignore[arg-type]
        torch.testing.assert_close(guided, steered, atol=1e-5, rtol=0)


def test_guidance_pulls_the_frozen_steps_to_the_leftover() -> None:
    rust, torch_loop, obs, cue, horizon = samplers()
    noise = torch.randn(2, horizon, 7, generator=torch.Generator().manual_seed(4))
    leftover = torch.randn(2, horizon, 7, generator=torch.Generator().manual_seed(5))
    d, s = 3, horizon // 2
    unguided = rust.sample(obs, cue, noise, 10)  # type: ignore[arg-type]
    guided = rust.sample(obs, cue, noise, 10, rtc=RtcInputs(leftover, d, s))  # type: ignore[arg-type]
    before = (unguided[:, :d] - leftover[:, :d]).abs().mean().item()
    after = (guided[:, :d] - leftover[:, :d]).abs().mean().item()
    assert after < 0.5 * before, (before, after)
    # The steps the new chunk alone decides (W = 0) are not pulled toward the leftover.
    tail_before = (unguided[:, horizon - s :] - leftover[:, horizon - s :]).abs().mean().item()
    tail_after = (guided[:, horizon - s :] - leftover[:, horizon - s :]).abs().mean().item()
    assert tail_after > 0.5 * tail_before
    on_torch = torch_loop.sample(obs, cue, noise, 10, rtc=RtcInputs(leftover, d, s))  # type: ignore[arg-type]
    torch.testing.assert_close(guided, on_torch, atol=1e-5, rtol=0)
