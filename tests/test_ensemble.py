"""An ensemble of pairs: its chunk is the mean of its members' chunks on the same inputs, each
member from its own noise; members that see the inputs differently are refused; the
evaluation's steered rows take the members."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cueflow_rt.eval.cli import methods_from_args, parser
from cueflow_rt.eval.methods import MethodSpec, build_method
from cueflow_rt.policy import CueflowVLA, save_base, tiny_base_config
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import AdapterConfig, CueAdapter, save_adapter
from cueflow_rt.steer.ensemble import MEMBER_SEED_STRIDE, EnsembleError, EnsemblePredictor
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)


def _pair(directory: Path, seed: int, **config: int) -> tuple[Path, Path]:
    torch.manual_seed(seed)
    cfg = tiny_base_config(**config)
    base = CueflowVLA(cfg)
    base.set_normalization(
        torch.full((7,), 0.5), torch.full((7,), 2.0), torch.zeros(7), torch.ones(7)
    )
    save_base(directory / "base", base)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid))
    with torch.no_grad():  # a non-zero adapter, so that the cue moves the chunk
        for p in adapter.parameters():
            p.add_(0.05 * torch.randn_like(p))
    save_adapter(directory / "adapter", adapter)
    return directory / "base", directory / "adapter"


def _inputs() -> tuple[object, ...]:
    sample = SyntheticFlowDataset(tiny_base_config(), episodes=1, frames_per_episode=1)[0]
    return sample["images"], sample["state"], sample["instruction"], sample["cue"]


def test_the_chunk_is_the_mean_of_the_members_chunks(tmp_path: Path) -> None:
    pairs = [_pair(tmp_path / name, seed) for name, seed in (("a", 0), ("b", 1))]
    ensemble = EnsemblePredictor([ChunkPredictor.from_checkpoints(*p) for p in pairs])
    ensemble.seed = 7
    ensemble.reset()  # as an episode's start does: the generators re-seeded from the seeds
    chunk = ensemble.predict(*_inputs())  # type: ignore[arg-type]
    alone = [
        ChunkPredictor.from_checkpoints(*p, seed=7 + i * MEMBER_SEED_STRIDE).predict(*_inputs())  # type: ignore[arg-type]
        for i, p in enumerate(pairs)
    ]
    np.testing.assert_allclose(chunk, np.mean(alone, axis=0), rtol=0, atol=1e-6)
    assert not np.allclose(alone[0], alone[1])  # the members differ; the mean is neither
    ensemble.reset()
    np.testing.assert_array_equal(ensemble.predict(*_inputs()), chunk)  # type: ignore[arg-type]


def test_members_start_from_different_noise(tmp_path: Path) -> None:
    pair = _pair(tmp_path / "a", 0)
    twins = EnsemblePredictor([ChunkPredictor.from_checkpoints(*pair) for _ in range(2)])
    twins.seed = 3
    twins.reset()
    assert [m.seed for m in twins.members] == [3, 3 + MEMBER_SEED_STRIDE]
    first, second = (m.predict(*_inputs()) for m in twins.members)  # type: ignore[arg-type]
    assert not np.allclose(first, second)


def test_one_member_is_that_member(tmp_path: Path) -> None:
    pair = _pair(tmp_path / "a", 0)
    alone = ChunkPredictor.from_checkpoints(*pair, seed=5)
    ensemble = EnsemblePredictor([ChunkPredictor.from_checkpoints(*pair, seed=5)])
    np.testing.assert_array_equal(ensemble.predict(*_inputs()), alone.predict(*_inputs()))  # type: ignore[arg-type]


def test_members_that_see_the_inputs_differently_are_refused(tmp_path: Path) -> None:
    base, adapter = _pair(tmp_path / "a", 0)
    steered = ChunkPredictor.from_checkpoints(base, adapter)
    with pytest.raises(EnsembleError, match="at least one"):
        EnsemblePredictor([])
    with pytest.raises(EnsembleError, match="unsteered"):
        EnsemblePredictor([steered, ChunkPredictor.from_checkpoints(base)])
    long_base, long_adapter = _pair(
        tmp_path / "long", 0, horizon=tiny_base_config().horizon // 2, execution_horizon=2
    )
    with pytest.raises(EnsembleError, match="horizon"):
        EnsemblePredictor([steered, ChunkPredictor.from_checkpoints(long_base, long_adapter)])


def test_the_evaluation_gives_the_members_to_the_steered_rows(tmp_path: Path) -> None:
    args = ["--base", "b", "--adapter", "a", "--expert", "--ensemble", "b2=a2"]
    specs = methods_from_args(parser().parse_args(args))
    assert {s.label: s.members for s in specs} == {
        "Base": (),
        "Ours": (("b2", "a2"),),
        "expert (oracle)": (),
    }
    with pytest.raises(SystemExit):
        methods_from_args(parser().parse_args(["--base", "b", "--ensemble", "b2=a2"]))
    with pytest.raises(SystemExit):
        methods_from_args(parser().parse_args([*args[:4], "--ensemble", "b2"]))
    with pytest.raises(ValueError, match="steered"):
        MethodSpec("Base", "policy", "b", members=(("b2", "a2"),))
    first, second = _pair(tmp_path / "a", 0), _pair(tmp_path / "b", 1)
    spec = MethodSpec("Ours", "policy", *map(str, first), members=(tuple(map(str, second)),))  # type: ignore[arg-type]
    method = build_method(spec)
    assert isinstance(method.predictor, EnsemblePredictor)  # type: ignore[attr-defined]
    assert len(method.predictor.members) == 2  # type: ignore[attr-defined]
