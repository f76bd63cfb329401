"""The built-in policy against the FlowPolicy protocol: shapes, time convention, prefix reuse."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from cueflow_rt.policy import (
    BaseConfig,
    CueflowVLA,
    FlowPolicy,
    Observation,
    WordTokenizer,
    collate_samples,
    tiny_base_config,
)
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.tokenizer import DEFAULT_VOCAB, UNK

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup() -> tuple[CueflowVLA, Observation]:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    model = CueflowVLA(cfg).eval()
    ds = SyntheticFlowDataset(cfg, episodes=3, frames_per_episode=1)
    batch = collate_samples([ds[i] for i in range(3)])
    return model, batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))


def test_tokenizer_is_word_level_with_a_fixed_vocabulary() -> None:
    tok = WordTokenizer(max_tokens=8)
    ids, mask = tok(["Pick up the RED bag!", "order #12 zzzunknown", ""])
    words = [[tok.vocab[int(i)] for i in row[m]] for row, m in zip(ids, mask, strict=True)]
    assert words[0] == ["pick", "up", "the", "red", "bag"]
    assert words[1] == ["order", "1", "2", UNK]  # digits one by one, unknown words -> <unk>
    assert mask[2].tolist() == [True] + [False] * 7  # an empty prompt still has a key
    assert WordTokenizer(DEFAULT_VOCAB).ids("box") == WordTokenizer(tuple(DEFAULT_VOCAB)).ids("box")
    with pytest.raises(ValueError):
        WordTokenizer(("a", "b"))


def test_default_horizons_satisfy_real_time_chunking_at_80_ms() -> None:
    cfg = BaseConfig()
    d = cfg.rtc_delay_steps()  # 80 ms round trip + 40 ms sampling at 15 Hz
    assert d == 2
    assert cfg.rtc_feasible(d)
    assert d <= cfg.execution_horizon <= cfg.horizon - d
    assert not dataclasses.replace(cfg, execution_horizon=1).rtc_feasible(d)


def test_implements_protocol_with_runtime_shapes(setup: tuple[CueflowVLA, Observation]) -> None:
    model, obs = setup
    assert isinstance(model, FlowPolicy)
    spec = model.spec
    prefix = model.encode_prefix(obs)
    x = torch.randn(3, spec.horizon, spec.action_dim)
    v, feature = model.step(prefix, x, torch.full((3,), 0.7))
    assert v.shape == (3, spec.horizon, spec.action_dim) and v.dtype == torch.float32
    assert feature.shape == (3, spec.horizon, spec.feature_dim)
    # The feature is the input of the action output projection.
    torch.testing.assert_close(model.action_out(feature), v, rtol=0, atol=0)
    # Per-token time (B, H) with equal entries equals per-sample time (B,).
    v_tok, _ = model.step(prefix, x, torch.full((3, spec.horizon), 0.7))
    torch.testing.assert_close(v_tok, v)


def test_prefix_is_reused_unchanged_and_without_grad(setup: tuple[CueflowVLA, Observation]) -> None:
    model, obs = setup
    prefix = model.encode_prefix(obs)
    assert not any(t.requires_grad for t in (*prefix.keys, *prefix.values))
    before = [t.clone() for t in (*prefix.keys, *prefix.values, prefix.key_mask)]
    x = torch.randn(3, model.spec.horizon, model.spec.action_dim)
    x_before = x.clone()
    first = model.step(prefix, x, torch.full((3,), 0.3))
    second = model.step(prefix, x, torch.full((3,), 0.3))
    assert torch.equal(first[0], second[0]) and torch.equal(first[1], second[1])
    after = [*prefix.keys, *prefix.values, prefix.key_mask]
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert torch.equal(x, x_before)


def test_time_and_images_reach_the_velocity(setup: tuple[CueflowVLA, Observation]) -> None:
    model, obs = setup
    prefix = model.encode_prefix(obs)
    x = torch.randn(3, model.spec.horizon, model.spec.action_dim)
    v_hi, _ = model.step(prefix, x, torch.full((3,), 0.9))
    v_lo, _ = model.step(prefix, x, torch.full((3,), 0.1))
    assert not torch.allclose(v_hi, v_lo)
    keep_all = torch.ones(3, model.config.num_visual_tokens, dtype=torch.bool)
    masked = keep_all.clone()
    masked[:, ::2] = False
    same = model.encode_prefix(dataclasses.replace(obs, visual_keep=keep_all))
    dropped = model.encode_prefix(dataclasses.replace(obs, visual_keep=masked))
    v_same, _ = model.step(same, x, torch.full((3,), 0.5))
    v_ref, _ = model.step(prefix, x, torch.full((3,), 0.5))
    v_drop, _ = model.step(dropped, x, torch.full((3,), 0.5))
    torch.testing.assert_close(v_same, v_ref)
    assert not torch.allclose(v_drop, v_ref)


def test_default_expert_fits_the_cpu_budget() -> None:
    from cueflow_rt.policy.model import count_parameters

    model = CueflowVLA(BaseConfig())
    assert count_parameters(model.expert_parameters()) <= 1_000_000
    assert BaseConfig().cue_grid == (16, 16)


def test_image_transform_puts_the_cue_on_the_policy_grid() -> None:
    pytest.importorskip("cv2")
    cfg = BaseConfig()
    transform = cfg.image_transform(1280, 720)  # a ZED 2 frame
    assert transform.grid_shape == cfg.cue_grid
    assert (transform.width, transform.height) == (cfg.image_size, cfg.image_size)
