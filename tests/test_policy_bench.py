"""The policy benchmark runs end to end (a smoke run: no timing is asserted)."""

from __future__ import annotations

from cueflow_rt.bench import policy as bench


def test_policy_benchmark_smoke(capsys: object) -> None:
    result = bench.run(rounds=2, warmup=1, num_steps=2)
    latency, ratios, params = result["latency"], result["ratios"], result["parameters"]
    assert isinstance(latency, dict) and isinstance(ratios, dict) and isinstance(params, dict)
    assert len(latency) == 8 and all(len(s) == 4 for s in latency.values())
    assert all(r > 0 for r in ratios.values())
    assert params["adapter_deployed"] < params["adapter"] < params["base"]
    assert "steered_over_unsteered_rust_p50" in bench.format_report(result)
