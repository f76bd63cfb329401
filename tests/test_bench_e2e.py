"""The end-to-end benchmark runs and reports sane figures (no timing is asserted)."""

from __future__ import annotations

import pytest

from cueflow_rt.bench import e2e


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_e2e_benchmark_reports_each_delay() -> None:
    rows = e2e.run(cycles=3, delays_ms=[0.0, 20.0], base=None, adapter=None)
    assert [r["delay_ms"] for r in rows] == [0.0, 20.0]
    for r in rows:
        assert r["cycles"] == 3 and 0 <= r["deadline_misses"] <= 3
        assert 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
    assert rows[1]["p50_ms"] >= 20.0  # the injected round trip is inside the latency
