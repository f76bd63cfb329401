"""Checkpoints (safetensors + JSON config) round-trip; training loops resume exactly; the
entry functions run a tiny smoke training end to end."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from cueflow_rt.policy import BaseConfig, CueflowVLA, load_base, save_base, tiny_base_config
from cueflow_rt.policy.config import config_from_dict, config_to_dict
from cueflow_rt.policy.loop import LoopConfig
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseTrainConfig, train_base, train_base_main
from cueflow_rt.steer import AdapterConfig, CueAdapter, load_adapter, save_adapter
from cueflow_rt.steer.train import AdapterTrainConfig, train_adapter, train_adapter_main

torch.set_num_threads(1)


def test_config_json_round_trip_and_strictness() -> None:
    cfg = tiny_base_config(horizon=6, execution_horizon=3)
    data = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(BaseConfig, data) == cfg  # tuples come back as tuples
    with pytest.raises(ValueError, match="unknown"):
        config_from_dict(BaseConfig, {**data, "widht": 3})
    a = AdapterConfig(
        feature_dim=8, action_dim=7, horizon=4, cue_grid=(8, 8), modulation="per_position"
    )
    assert config_from_dict(AdapterConfig, json.loads(json.dumps(config_to_dict(a)))) == a


def test_base_and_adapter_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    base = CueflowVLA(tiny_base_config())
    base.set_normalization(torch.rand(7), torch.rand(7) + 0.5, torch.rand(7), torch.rand(7) + 0.5)
    save_base(tmp_path / "base", base)
    loaded = load_base(tmp_path / "base")
    assert loaded.config == base.config
    state, again = base.state_dict(), loaded.state_dict()
    assert state.keys() == again.keys() and all(torch.equal(state[k], again[k]) for k in state)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_position"))
    with torch.no_grad():
        adapter.film.out.weight.fill_(0.25)
    save_adapter(tmp_path / "adapter", adapter)
    restored = load_adapter(tmp_path / "adapter")
    assert restored.config == adapter.config
    assert torch.equal(restored.film.out.weight, adapter.film.out.weight)
    with pytest.raises(ValueError, match="cueflow_adapter"):
        load_base(tmp_path / "adapter")


def test_base_training_resumes_exactly(tmp_path: Path) -> None:
    cfg = tiny_base_config()
    ds = SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=2)
    train_cfg = BaseTrainConfig(
        loop=LoopConfig(steps=4, batch_size=4, lr=1e-3, warmup_steps=1, save_every=100),
        generic_prompt_prob=0.5,
    )
    straight = train_base(ds, cfg, train_cfg, tmp_path / "straight")
    train_base(ds, cfg, train_cfg, tmp_path / "resumed", stop_after=2)  # "interrupted" at step 2
    state = torch.load(tmp_path / "resumed" / "train_state.pt", weights_only=True)
    assert state["step"] == 2
    resumed = train_base(ds, cfg, train_cfg, tmp_path / "resumed")
    a, b = straight.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = CueflowVLA(cfg).state_dict()
    assert not all(torch.equal(a[k], fresh[k]) for k in a)


def test_adapter_training_resumes_exactly(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg)
    ds = SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=2)
    adapter_cfg = AdapterConfig.for_policy(base.spec, cfg.cue_grid)
    train_cfg = AdapterTrainConfig(
        loop=LoopConfig(steps=4, batch_size=4, lr=1e-3, warmup_steps=1, save_every=100),
        swap_prob=0.5,
    )
    tok = WordTokenizer(cfg.vocab, cfg.max_tokens)
    kw = dict(num_visual_tokens=cfg.num_visual_tokens)
    straight = train_adapter(ds, base, tok, adapter_cfg, train_cfg, tmp_path / "a", **kw)  # type: ignore[arg-type]
    train_adapter(ds, base, tok, adapter_cfg, train_cfg, tmp_path / "b", stop_after=3, **kw)  # type: ignore[arg-type]
    resumed = train_adapter(ds, base, tok, adapter_cfg, train_cfg, tmp_path / "b", **kw)  # type: ignore[arg-type]
    a, b = straight.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_entry_functions_smoke(tmp_path: Path) -> None:
    base_dir, adapter_dir = tmp_path / "base", tmp_path / "adapter"
    common = [
        "--dataset",
        "synthetic:3",
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--warmup-steps",
        "1",
    ]
    assert train_base_main([*common, "--out", str(base_dir), "--tiny"]) == 0
    assert (base_dir / "model.safetensors").exists() and (base_dir / "config.json").exists()
    argv = [
        *common,
        "--out",
        str(adapter_dir),
        "--base",
        str(base_dir),
        "--modulation",
        "per_position",
    ]
    assert train_adapter_main(argv) == 0
    adapter = load_adapter(adapter_dir)
    assert adapter.config.modulation == "per_position"
    assert json.loads((adapter_dir / "base_ref.json").read_text())["base"] == str(base_dir)
    # Fine-tuning from the pretrained base keeps its config.
    assert train_base_main([*common, "--out", str(tmp_path / "ft"), "--init", str(base_dir)]) == 0
    assert load_base(tmp_path / "ft").config == load_base(base_dir).config


def test_generic_prompt_replacement_never_silently_skips() -> None:
    from cueflow_rt.policy import collate_samples
    from cueflow_rt.policy.train import choose_instructions

    cfg = tiny_base_config()
    samples = [SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=1)[i] for i in range(4)]
    batch = collate_samples(samples)
    g = torch.Generator().manual_seed(0)
    assert choose_instructions(batch, 1.0, g) == [s["deploy_instruction"] for s in samples]
    assert choose_instructions(batch, 0.0, g) == [s["instruction"] for s in samples]
    for s in samples:
        del s["deploy_instruction"]
    bare = collate_samples(samples)
    assert choose_instructions(bare, 1.0, g, fallback="pick up the bag") == ["pick up the bag"] * 4
    with pytest.raises(ValueError, match="deploy_instruction"):
        choose_instructions(bare, 1.0, g)


def test_data_loader_workers_do_not_change_the_batches() -> None:
    from cueflow_rt.policy.loop import iterate_batches

    cfg = tiny_base_config()
    ds = SyntheticFlowDataset(cfg, episodes=6, frames_per_episode=2)
    loop = LoopConfig(steps=7, batch_size=4, seed=3)
    serial = list(iterate_batches(ds, loop, start=2))
    parallel = list(iterate_batches(ds, replace(loop, num_workers=2), start=2))
    assert [s for s, _ in serial] == [s for s, _ in parallel] == list(range(2, 7))
    for (_, a), (_, b) in zip(serial, parallel, strict=True):
        assert torch.equal(a.actions, b.actions) and a.instructions == b.instructions
    # Each epoch visits every sample once (12 samples, batches of 4: 3 per epoch).
    first_epoch = torch.cat([b.actions for _, b in list(iterate_batches(ds, loop, 0))[:3]])
    assert len({tuple(x.flatten().tolist()) for x in first_epoch}) == 12
