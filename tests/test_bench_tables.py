"""The integrator and queue benchmarks run end to end (briefly) and print their tables from the
typed rows (a smoke run: no timing is asserted)."""

from __future__ import annotations

import pytest

from cueflow_rt.bench import integrate, queue


def test_the_integrate_table_has_a_row_per_shape_and_call() -> None:
    rows = integrate.run(number=20, repeat=1)
    assert [(r.shape, r.what) for r in rows] == [
        (shape, what) for shape in integrate.SHAPES for what in ("step", "10-step loop")
    ]
    assert all(r.numpy_over_rust == r.us["numpy"] / r.us["rust"] > 0 for r in rows)
    text = integrate.format_table(rows)
    assert text.count("\n") == 1 + len(rows) and "| (1, 50, 32) | step |" in text


def test_the_queue_table_ends_with_the_contended_figures(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert queue.main(["--number", "20", "--repeat", "1", "--contended-samples", "200"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(": ")[1].split(" |")[0] for line in lines[-3:]] == ["p50", "p99", "max"]
    latency = queue.contended(200)
    assert 0 < latency.p50 <= latency.p99 <= latency.max
