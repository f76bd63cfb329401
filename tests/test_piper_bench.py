"""The codec benchmark runs end to end (it checks our frames equal piper-sdk's before timing)."""

from __future__ import annotations

import pytest

from cueflow_rt.bench import codec


def test_codec_bench_runs(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("piper_sdk")
    assert codec.main(["--iterations", "20", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "identical bytes" in out
    assert "cueflow list" in out and "piper-sdk" in out
