"""The compiled action expert serves the chunks the eager one does, in every sampling path, with
one noise draw per chunk or several."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cueflow_rt.policy import tiny_base_config
from cueflow_rt.policy.compiled import is_compiled, restore_expert
from cueflow_rt.policy.errors import ExpertCompileError
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc_predict import predict_rtc


def _predictor(samples: int = 1) -> ChunkPredictor:
    torch.manual_seed(0)
    # declared trained with committed prefixes, so both real-time chunking paths serve
    base = CueflowVLA(dataclasses.replace(tiny_base_config(), rtc_prefix_delays=(1.0, 1.0, 1.0)))
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_position"))
    with torch.no_grad():  # a non-zero head: the modulation does work
        adapter.film.out.weight.normal_(0.0, 0.05)
    return ChunkPredictor(base, adapter, integrator="rust", samples=samples)


def _inputs(predictor: ChunkPredictor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = predictor.base.config
    rng = np.random.default_rng(3)
    images = rng.integers(0, 255, (c.num_cameras, 3, c.image_size, c.image_size), np.uint8)
    state = rng.normal(0, 0.3, c.state_dim).astype(np.float32)
    cue = rng.random(c.cue_grid).astype(np.float32)
    return images, state, cue


def _chunks(predictor: ChunkPredictor) -> dict[str, np.ndarray]:
    images, state, cue = _inputs(predictor)
    leftover = np.zeros((5, predictor.base.config.action_dim), np.float32)
    out = {}
    predictor.reset()
    out["plain"] = predictor.predict(images, state, "pick the bag", cue)
    for method in ("trained", "guided"):
        predictor.reset()
        out[method] = predict_rtc(
            predictor, images, state, "pick the bag", cue, leftover, 2, 4, method=method
        )
    return out


@pytest.mark.parametrize("samples", [1, 3])  # 3: the draws share one broadcast prefix
def test_compiled_expert_gives_the_eager_chunks(samples: int) -> None:
    predictor = _predictor(samples)
    eager = _chunks(predictor)
    seconds = predictor.compile_expert()
    assert seconds > 0 and is_compiled(predictor.base)  # type: ignore[arg-type]
    compiled = _chunks(predictor)
    for name, chunk in eager.items():
        np.testing.assert_allclose(compiled[name], chunk, atol=1e-4, err_msg=name)
    assert not np.allclose(eager["plain"], eager["trained"])  # the paths differ: a real check
    restore_expert(predictor.base)  # type: ignore[arg-type]
    assert not is_compiled(predictor.base)  # type: ignore[arg-type]
    np.testing.assert_array_equal(_chunks(predictor)["plain"], eager["plain"])


def test_a_lerobot_base_is_refused_before_anything_compiles() -> None:
    predictor = _predictor()
    predictor.base = torch.nn.Linear(1, 1)  # type: ignore[assignment]  # not the built-in base
    with pytest.raises(ExpertCompileError):
        predictor.compile_expert()
