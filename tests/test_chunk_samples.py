"""Several noise draws per chunk: integrated as one batch, the chunk is their mean; one draw is
the chunk as sampled before, bit for bit."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt.eval.cli import methods_from_args, parser
from cueflow_rt.eval.methods import MethodSpec, build_method
from cueflow_rt.noise_scale import check_chunk_samples, chunk_samples_arg
from cueflow_rt.policy import CueflowVLA, save_base, tiny_base_config
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import AdapterConfig, CueAdapter, SteerOptions, save_adapter
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)


def _checkpoints(tmp_path: Path) -> tuple[Path, Path, dict[str, object]]:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg)
    base.set_normalization(
        torch.full((7,), 0.5), torch.full((7,), 2.0), torch.zeros(7), torch.ones(7)
    )
    save_base(tmp_path / "base", base)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid))
    with torch.no_grad():  # a non-zero adapter, so that the cue changes every draw's velocity
        for p in adapter.parameters():
            p.add_(0.05 * torch.randn_like(p))
    save_adapter(tmp_path / "adapter", adapter)
    sample = SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]
    return tmp_path / "base", tmp_path / "adapter", sample


def test_the_chunk_is_the_mean_of_its_draws_each_sampled_alone(tmp_path: Path) -> None:
    base, adapter, sample = _checkpoints(tmp_path)
    args = (sample["images"], sample["state"], sample["instruction"], sample["cue"])
    many = ChunkPredictor.from_checkpoints(base, adapter, seed=3, samples=4)
    one = ChunkPredictor.from_checkpoints(base, adapter, seed=3)
    chunk = many.predict(*args)
    many.reset()
    noise = many.next_noise()
    assert noise.shape[0] == 4
    obs, cue = one.model_inputs(*args)
    rows = [one.sampler.sample(obs, cue, noise[i : i + 1], one.num_steps, SteerOptions())
            for i in range(4)]  # fmt: skip
    alone = [one.to_raw(r, obs.state) for r in rows]
    np.testing.assert_allclose(chunk, np.mean(alone, axis=0), rtol=0, atol=1e-5)
    assert not np.allclose(alone[0], alone[1])  # the draws differ; their mean is not one of them


def test_one_draw_is_the_plain_sample(tmp_path: Path) -> None:
    base, adapter, sample = _checkpoints(tmp_path)
    args = (sample["images"], sample["state"], sample["instruction"], sample["cue"])
    default = ChunkPredictor.from_checkpoints(base, adapter, seed=3)
    one = ChunkPredictor.from_checkpoints(base, adapter, seed=3, samples=1)
    assert np.array_equal(default.predict(*args), one.predict(*args))
    assert default.next_noise().shape[0] == 1


def test_more_draws_bring_the_chunk_nearer_its_expectation(tmp_path: Path) -> None:
    """The spread of the chunk over noise seeds falls with the draws it averages."""
    base, adapter, sample = _checkpoints(tmp_path)
    args = (sample["images"], sample["state"], sample["instruction"], sample["cue"])

    def spread(samples: int) -> float:
        chunks = [ChunkPredictor.from_checkpoints(base, adapter, seed=s, samples=samples)
                  .predict(*args) for s in range(12)]  # fmt: skip
        return float(np.std(chunks, axis=0).mean())

    assert spread(8) < 0.6 * spread(1)


def test_guided_rtc_samples_the_draws_as_one_batch(tmp_path: Path) -> None:
    from cueflow_rt.steer.rtc_predict import predict_rtc

    base, adapter, sample = _checkpoints(tmp_path)
    args = (sample["images"], sample["state"], sample["instruction"], sample["cue"])
    many = ChunkPredictor.from_checkpoints(base, adapter, seed=3, samples=3)
    leftover = many.predict(*args)[4:]
    guided = predict_rtc(many, *args, leftover, 2, 4, method="guided")
    assert guided.shape == (many.base.config.horizon, 7)
    assert np.isfinite(guided).all()


def test_the_draw_count_is_checked_and_declared(tmp_path: Path) -> None:
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.service import CueSteeredPolicy

    base, adapter, _ = _checkpoints(tmp_path)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="samples"):
            check_chunk_samples(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="samples"):
            ChunkPredictor.from_checkpoints(base, samples=bad)  # type: ignore[arg-type]
    for text in ("0", "-1", "two", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            chunk_samples_arg(text)
    assert chunk_samples_arg("8") == 8
    served = ChunkPredictor.from_checkpoints(base, adapter, samples=4)
    assert CueSteeredPolicy(served, OfflineBackend()).action_spec.extras["chunk_samples"] == 4


def test_the_evaluation_gives_the_draw_count_to_the_learned_rows_only() -> None:
    args = ["--base", "b", "--adapter", "a", "--expert", "--chunk-samples", "4"]
    specs = methods_from_args(parser().parse_args(args))
    assert {s.label: s.chunk_samples for s in specs} == {
        "Base": 4,
        "Ours": 4,
        "expert (oracle)": 1,
    }
    with pytest.raises(ValueError, match="learned policy"):
        MethodSpec("expert", "expert", chunk_samples=4)
    with pytest.raises(SystemExit):
        parser().parse_args(["--base", "b", "--chunk-samples", "0"])


def test_the_evaluation_gives_the_flow_steps_to_the_learned_rows_only(tmp_path: Path) -> None:
    args = ["--base", "b", "--adapter", "a", "--expert", "--flow-steps", "20"]
    specs = methods_from_args(parser().parse_args(args))
    assert {s.label: s.flow_steps for s in specs} == {
        "Base": 20,
        "Ours": 20,
        "expert (oracle)": None,
    }
    with pytest.raises(ValueError, match="learned policy"):
        MethodSpec("expert", "expert", flow_steps=20)
    with pytest.raises(ValueError, match="flow steps"):
        MethodSpec("Base", "policy", "b", flow_steps=0)
    with pytest.raises(SystemExit):
        parser().parse_args(["--base", "b", "--flow-steps", "0"])
    base, adapter, _ = _checkpoints(tmp_path)
    steered = build_method(MethodSpec("Ours", "policy", str(base), str(adapter), flow_steps=3))
    assert steered.predictor.num_steps == 3  # type: ignore[attr-defined]
    plain = build_method(MethodSpec("Base", "policy", str(base)))
    assert plain.predictor.num_steps == tiny_base_config().num_steps  # type: ignore[attr-defined]


def test_the_draws_share_one_encoding_of_the_observation(tmp_path: Path) -> None:
    base, adapter, sample = _checkpoints(tmp_path)
    predictor = ChunkPredictor.from_checkpoints(base, adapter, samples=5)
    encoded = []
    original = predictor.base.encode_prefix

    def counted(obs: Any) -> Any:
        encoded.append(obs.batch_size)
        return original(obs)

    predictor.base.encode_prefix = counted  # type: ignore[method-assign]
    predictor.predict(sample["images"], sample["state"], sample["instruction"], sample["cue"])
    assert encoded == [1]
