"""Episode records as types: the results files in the repository read back, and write the very
same lines; what is not a record is refused with a typed error, and the runner reruns its pair."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cueflow_rt import CueflowError
from cueflow_rt.eval.episode import CloseEvent, EpisodeRecord, EpisodeSpec, RecordFormatError

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def _lines(name: str) -> list[str]:
    return (RESULTS / name).read_text().splitlines()


def test_a_results_file_reads_back_to_the_same_bytes() -> None:
    lines = _lines("dagger/heldout_episodes.jsonl")
    assert lines
    for line in lines:
        record = EpisodeRecord.from_json(json.loads(line))
        assert isinstance(record.episode, EpisodeSpec)
        assert json.dumps(record.to_json()) == line


@pytest.mark.parametrize(
    "name", ["random_training_episodes.jsonl", "baselines_random_episodes.jsonl"]
)
def test_records_without_the_nearest_other_bag_read_it_as_null(name: str) -> None:
    for line in _lines(name):
        data = json.loads(line)
        assert "closest_other_m" not in data
        record = EpisodeRecord.from_json(data)
        assert record.closest_other_m is None
        assert record.to_json() == data | {"closest_other_m": None}


def _one() -> dict[str, object]:
    data = json.loads(_lines("dagger/heldout_episodes.jsonl")[0])
    assert isinstance(data, dict)
    return data


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"steps": "ten"}, "steps"),
        ({"success": 1}, "success"),
        ({"chunks": True}, "chunks"),
        ({"closest_approach_m": "far"}, "closest_approach_m"),
        ({"delivered": "bag_black"}, "delivered"),
        ({"episode": {"setting": "I"}}, "episode"),
        ({"episode": [1, 2]}, "episode"),
    ],
)
def test_a_mistyped_record_is_refused(change: dict[str, object], message: str) -> None:
    with pytest.raises(RecordFormatError, match=message) as caught:
        EpisodeRecord.from_json(_one() | change)
    assert isinstance(caught.value, CueflowError)


def test_a_record_without_a_field_is_refused() -> None:
    data = _one()
    del data["outcome"]
    with pytest.raises(RecordFormatError, match="outcome"):
        EpisodeRecord.from_json(data)
    with pytest.raises(RecordFormatError):
        EpisodeRecord.from_json(["not", "a", "record"])


def test_the_runner_skips_lines_that_are_not_records(tmp_path: Path) -> None:
    from cueflow_rt.eval.runner import read_records

    good = _one()
    other = _one() | {"key": "Base|elsewhere"}
    del other["steps"]
    path = tmp_path / "episodes.jsonl"
    path.write_text("\n".join([json.dumps(good), json.dumps(other), '{"key": "x"}', "[1]"]))
    records = read_records(path)
    assert list(records) == [good["key"]]
    assert records[str(good["key"])].to_json() == good


def test_a_first_close_reads_back_and_a_broken_one_is_refused() -> None:
    close = {"step": 120, "distance_m": 0.034, "jaw_deg": 21.0, "height_m": -0.02}
    data = _one() | {"first_close": close}
    record = EpisodeRecord.from_json(data)
    assert record.first_close == CloseEvent(120, 0.034, 21.0, -0.02)
    assert record.to_json() == data
    assert "first_close" not in EpisodeRecord.from_json(_one()).to_json()  # none: left out
    for broken in ({**close, "step": 1.5}, {**close, "jaw_deg": "wide"}, [1, 2]):
        with pytest.raises(RecordFormatError, match="first_close"):
            EpisodeRecord.from_json(data | {"first_close": broken})
    partial = dict(close)
    del partial["height_m"]
    with pytest.raises(RecordFormatError, match="height_m"):
        EpisodeRecord.from_json(data | {"first_close": partial})


def test_the_close_table_counts_closes_inside_both_grasp_limits() -> None:
    from dataclasses import replace

    from cueflow_rt.eval.report import close_table

    base = EpisodeRecord.from_json(_one())
    records = [
        replace(base, first_close=CloseEvent(10, 0.02, 10.0, 0.0)),  # inside both
        replace(base, first_close=CloseEvent(10, 0.02, 40.0, 0.0)),  # the jaws misaligned
        replace(base, first_close=CloseEvent(10, 0.05, 10.0, -0.04)),  # beside the handle
        replace(base, first_close=None),  # never closed
    ]
    row = close_table(records).splitlines()[-1]
    assert row == f"| {base.method} | {base.episode.cell} | 4 | 3 | 2.0 | 10 | 0.0 | 1 | - | - |"
    counted = [
        replace(records[0], missed_closes=0, first_grasp="bag_black"),  # grasped at once
        replace(records[1], missed_closes=1, first_grasp=None),  # missed, never again
        replace(records[2], missed_closes=3, first_grasp="bag_black"),  # missed, retried, held
        replace(records[3], missed_closes=0, first_grasp=None),
    ]
    row = close_table(counted).splitlines()[-1]
    assert row.endswith("| 1 | 1 | 1 |")


def test_missed_closes_read_back_and_a_broken_count_is_refused() -> None:
    record = EpisodeRecord.from_json(_one() | {"missed_closes": 2})
    assert record.missed_closes == 2 and record.to_json()["missed_closes"] == 2
    assert EpisodeRecord.from_json(_one()).missed_closes is None  # older files: unknown
    assert "missed_closes" not in EpisodeRecord.from_json(_one()).to_json()
    for broken in (-1, 1.5, True, "2"):
        with pytest.raises(RecordFormatError, match="missed_closes"):
            EpisodeRecord.from_json(_one() | {"missed_closes": broken})
