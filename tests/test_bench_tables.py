"""The integrator and queue benchmarks run end to end (briefly) and print their tables from the
typed rows (a smoke run: no timing is asserted)."""

from __future__ import annotations

import json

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


def test_a_grounding_cell_summary_keeps_its_json_keys() -> None:
    from cueflow_rt.bench.grounding import CellResult

    cell = CellResult("III", "training", "first frame", n=4, correct=3, peak_hits=3)
    cell.outcomes.update(Grounded=3, NotFound=1)
    cell.centroid_errors += [0.5, 1.5, 1.0]
    cell.misses.append("7: NotFound: no tag reads 3")
    summary = cell.summary()
    assert (summary.top1_accuracy, summary.median_centroid_error_patches) == (0.75, 1.0)
    assert summary.median_iou is None and summary.tag_visible_top1 is None
    figures = json.loads(json.dumps(summary.to_json()))
    assert list(figures) == [
        "setting",
        "viewpoint",
        "condition",
        "n",
        "top1_accuracy",
        "wrong_object",
        "parse_failures",
        "outcomes",
        "median_centroid_error_patches",
        "p95_centroid_error_patches",
        "cue_peak_on_target",
        "median_iou",
        "median_ground_ms",
        "median_ground_cpu_ms",
        "tag_visible_n",
        "tag_visible_top1",
        "tag_hidden_by_arm",
        "misses",
    ]
    assert figures["outcomes"] == {"Grounded": 3, "NotFound": 1}
    assert figures["misses"] == ["7: NotFound: no tag reads 3"]
    assert CellResult("I", "training", "first frame").summary().top1_accuracy is None
