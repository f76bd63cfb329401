"""The policy benchmark runs end to end (a smoke run: no timing is asserted)."""

from __future__ import annotations

import json
from dataclasses import fields

from cueflow_rt.bench import policy as bench


def test_policy_benchmark_smoke(capsys: object) -> None:
    result = bench.run(rounds=2, warmup=1, num_steps=2)
    latency, ratios, params = result.latency, result.ratios, result.parameters
    assert len(latency) == 8
    assert all(0 < s.min_ms <= s.p50_ms <= s.p99_ms for s in latency.values())
    optional = {
        "compiled_over_eager_steered_p50",
        "compiled_over_eager_unsteered_p50",
        "draws_over_one_steered_p50",
    }
    assert all(getattr(ratios, f.name) > 0 for f in fields(ratios) if f.name not in optional)
    assert all(getattr(ratios, name) is None for name in optional)  # not asked for
    assert "compiled_over" not in bench.format_report(result)
    assert "draws" not in bench.format_report(result)
    assert params.adapter_deployed < params.adapter < params.base
    assert "steered_over_unsteered_rust_p50" in bench.format_report(result)
    figures = json.loads(json.dumps(result.to_json()))
    assert list(figures) == ["config", "parameters", "latency", "ratios"]
    assert list(figures["latency"]) == list(latency)
    assert all(
        list(s) == ["min_ms", "p50_ms", "p99_ms", "mean_ms"] for s in figures["latency"].values()
    )
    assert figures["ratios"]["torch_over_rust_steered_p50"] == ratios.torch_over_rust_steered_p50
    assert figures["parameters"]["base"] == params.base


def test_policy_benchmark_times_a_compiled_expert_beside_the_eager_one() -> None:
    result = bench.run(rounds=2, warmup=1, num_steps=2, compiled=True)
    assert len(result.latency) == 10
    assert "chunk steered, compiled expert (rust)" in result.latency
    assert result.ratios.compiled_over_eager_steered_p50 is not None
    assert result.ratios.compiled_over_eager_steered_p50 > 0
    assert "compiled_over_eager_unsteered_p50" in bench.format_report(result)


def test_policy_benchmark_times_chunks_of_several_draws() -> None:
    result = bench.run(rounds=2, warmup=1, num_steps=2, chunk_samples=(2, 4))
    assert len(result.latency) == 10
    assert "chunk steered, 4 draws averaged (rust)" in result.latency
    draws = result.ratios.draws_over_one_steered_p50
    assert draws is not None and set(draws) == {2, 4} and all(r > 0 for r in draws.values())
    assert "draws_over_one_steered_p50[4]" in bench.format_report(result)
    figures = json.loads(json.dumps(result.to_json()))
    assert set(figures["ratios"]["draws_over_one_steered_p50"]) == {"2", "4"}
