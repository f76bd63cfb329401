"""The tick benchmark runs end to end (briefly): emulator process, bridge, detection trials."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from cueflow_rt.bench import tick


@pytest.mark.slow
def test_tick_benchmark_prints_its_figures(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-n", "true"]).returncode:
        pytest.skip("needs unshare -n for udp_multicast in a private network namespace")
    out = tmp_path / "tick.json"
    assert tick.main(["--seconds", "1", "--trials", "1", "--no-torch", "--json", str(out)]) == 0
    printed = capfd.readouterr().out
    assert "alone" in printed and "silent feedback -> e-stop" in printed
    figures = json.loads(out.read_text())
    assert figures["alone"]["ticks"] > 100
    (detected,) = figures["detection"]["from_signal_s"]
    assert detected > 0.0  # a measured figure; its bound is for the benchmark to report
