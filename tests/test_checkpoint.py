"""Checkpoints (safetensors + JSON config) round-trip; training loops resume exactly; the
entry functions run a tiny smoke training end to end."""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors.torch import save_file
from tiny_runs import TINY_RUN

from cueflow_rt.policy import BaseConfig, CueflowVLA, load_base, save_base, tiny_base_config
from cueflow_rt.policy.checkpoint import (
    WEIGHTS,
    CheckpointError,
    complete_interrupted_write,
    load_train_state,
    manifest_step,
)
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
    assert train_base_main([*TINY_RUN, "--out", str(base_dir), "--tiny"]) == 0
    assert (base_dir / "model.safetensors").exists() and (base_dir / "config.json").exists()
    argv = [
        *TINY_RUN,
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
    assert train_base_main([*TINY_RUN, "--out", str(tmp_path / "ft"), "--init", str(base_dir)]) == 0
    assert load_base(tmp_path / "ft").config == load_base(base_dir).config


def test_generic_prompt_replacement_never_silently_skips() -> None:
    from cueflow_rt.policy import collate_samples
    from cueflow_rt.policy.flow_loss import choose_instructions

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


# ---- a checkpoint is one unit ------------------------------------------------------------------


class Killed(BaseException):
    """A kill at this point: nothing of the writer runs after it (no except, no cleanup)."""


def count_or_kill(monkeypatch: pytest.MonkeyPatch, kill_at: int | None) -> Iterator[int]:
    """Counts every rename and fsync (the points between a checkpoint's writes); raises
    :class:`Killed` instead of performing call number ``kill_at``."""
    counter = itertools.count()

    def wrap(real: Any) -> Any:
        def point(*args: Any, **kwargs: Any) -> Any:
            if next(counter) == kill_at:
                raise Killed
            return real(*args, **kwargs)

        return point

    monkeypatch.setattr(os, "replace", wrap(os.replace))
    monkeypatch.setattr(os, "fsync", wrap(os.fsync))
    return counter


def test_a_kill_at_any_point_of_a_checkpoint_write_resumes_as_if_uninterrupted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg)
    ds = SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=2)
    adapter_cfg = AdapterConfig.for_policy(base.spec, cfg.cue_grid)
    train_cfg = AdapterTrainConfig(
        loop=LoopConfig(steps=3, batch_size=4, lr=1e-3, warmup_steps=1, save_every=2)
    )  # checkpoints at steps 2 and 3
    tok = WordTokenizer(cfg.vocab, cfg.max_tokens)

    def train(out: Path) -> CueAdapter:
        return train_adapter(ds, base, tok, adapter_cfg, train_cfg, out,  # type: ignore[arg-type]
                             num_visual_tokens=cfg.num_visual_tokens)  # fmt: skip

    with monkeypatch.context() as counting:
        counter = count_or_kill(counting, None)
        straight = train(tmp_path / "straight").state_dict()
        points = next(counter)
    assert points >= 6  # at least a rename per file per checkpoint
    for kill_at in range(points):
        out = tmp_path / f"killed-{kill_at}"
        with monkeypatch.context() as killing, pytest.raises(Killed):
            count_or_kill(killing, kill_at)
            train(out)
        resumed = train(out).state_dict()
        assert all(torch.equal(straight[k], resumed[k]) for k in straight), f"kill at {kill_at}"
        assert load_train_state(out)["step"] == 3  # type: ignore[index]


def test_files_from_different_writes_are_refused(tmp_path: Path) -> None:
    torch.manual_seed(0)
    save_base(tmp_path / "base", CueflowVLA(tiny_base_config()))
    assert manifest_step(tmp_path / "base") is None  # a plain save has no training step
    other = {k: v.contiguous() for k, v in CueflowVLA(tiny_base_config()).state_dict().items()}
    save_file(other, str(tmp_path / "base" / WEIGHTS))  # written behind the manifest's back
    with pytest.raises(CheckpointError, match="does not match the manifest"):
        load_base(tmp_path / "base")


def test_an_unfinished_write_is_refused_until_the_writer_finishes_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config())
    save_base(tmp_path / "base", model)
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    with monkeypatch.context() as killing, pytest.raises(Killed):
        count_or_kill(killing, 4)  # 2 files fsynced, the pending manifest fsynced and renamed
        save_base(tmp_path / "base", model)
    assert (tmp_path / "base" / "manifest.pending.json").exists()
    with pytest.raises(CheckpointError, match="interrupted"):
        load_base(tmp_path / "base")
    assert complete_interrupted_write(tmp_path / "base")
    loaded = load_base(tmp_path / "base")
    assert torch.equal(next(loaded.parameters()), next(model.parameters()))


def test_the_checkpoints_written_before_manifests_still_load() -> None:
    shipped = Path(__file__).resolve().parents[1] / "checkpoints"
    if not (shipped / "base" / WEIGHTS).exists():
        pytest.skip("no shipped checkpoints in this checkout")
    assert not (shipped / "base" / "manifest.json").exists()
    base = load_base(shipped / "base")
    adapter = load_adapter(shipped / "adapter")
    assert adapter.config.cue_grid == base.config.cue_grid


# ---- an adapter stays on its base --------------------------------------------------------------


def test_resuming_an_adapter_on_another_base_needs_an_explicit_yes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, second = tmp_path / "base1", tmp_path / "base2"
    assert train_base_main([*TINY_RUN, "--out", str(first), "--tiny", "--seed", "0"]) == 0
    assert train_base_main([*TINY_RUN, "--out", str(second), "--tiny", "--seed", "1"]) == 0
    adapter = tmp_path / "adapter"
    argv = [*TINY_RUN, "--out", str(adapter)]
    assert train_adapter_main([*argv, "--base", str(first)]) == 0
    recorded = json.loads((adapter / "base_ref.json").read_text())
    capsys.readouterr()
    assert train_adapter_main([*argv, "--base", str(second)]) == 2
    assert "--allow-base-change" in capsys.readouterr().err
    assert json.loads((adapter / "base_ref.json").read_text()) == recorded  # the record stands
    assert train_adapter_main([*argv, "--base", str(first)]) == 0  # the same base resumes
    assert train_adapter_main([*argv, "--base", str(second), "--allow-base-change"]) == 0
    ref = json.loads((adapter / "base_ref.json").read_text())
    assert ref["base"] == str(second) and ref["previous"] == [recorded]
    assert ref["sha256"] != recorded["sha256"]
