"""The tick benchmark runs end to end (briefly): emulator process, bridge, detection trials."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from cueflow_rt.arm.tick_timing import TimingSummary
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


def _timing(ticks: int) -> TimingSummary:
    return TimingSummary(ticks, 1e-3, 2e-3, 3e-3, 5e-3, 1e-5, 5e-5, 1e-4, 0)


def _result(
    alone_stopped: str = "",
    with_torch: tick.PhaseResult | None = None,
    torch_missing: bool = False,
    detection: tick.DetectionTrials | None = None,
) -> tick.TickBenchResult:
    return tick.TickBenchResult(
        interface="udp_multicast",
        seconds_per_phase=1.0,
        cpus=2,
        scheduling="SCHED_OTHER (asked for)",
        no_bus_io=_timing(4000),
        alone=tick.PhaseResult(_timing(200), alone_stopped),
        with_torch=with_torch,
        torch_missing=torch_missing,
        detection=detection or tick.DetectionTrials(),
    )


def test_the_figures_keep_their_json_keys() -> None:
    detection = tick.DetectionTrials((0.0502,), (0.0511,))
    full = _result(with_torch=tick.PhaseResult(_timing(201), ""), detection=detection)
    figures = json.loads(json.dumps(full.to_json()))
    assert list(figures) == [
        "interface",
        "seconds_per_phase",
        "cpus",
        "scheduling",
        "no_bus_io",
        "alone",
        "with_torch",
        "detection",
    ]
    assert figures["with_torch"]["ticks"] == 201 and figures["with_torch"]["stopped"] == ""
    assert list(figures["alone"])[-1] == "stopped"
    assert figures["detection"] == {"from_signal_s": [0.0502], "from_last_joint_frame_s": [0.0511]}
    assert "with_torch" not in _result().to_json()
    text = tick.format_report(full, 0.05)
    assert "with torch (1 thread)" in text and "(timeout 50 ms)" in text


def test_a_stopped_phase_skips_the_detection_trials_in_the_report() -> None:
    stopped = _result(alone_stopped="e-stopped after 0.4 s: feedback_stale")
    text = tick.format_report(stopped, 0.05)
    assert "alone" in text and "e-stopped after 0.4 s: feedback_stale" in text
    assert "detection trials skipped" in text and "silent feedback" not in text
    missing = tick.format_report(_result(torch_missing=True), 0.05)
    assert "torch is not installed, phase skipped" in missing
    assert "detection trials skipped" not in missing
    torch_stopped = _result(with_torch=tick.PhaseResult(_timing(90), "e-stopped after 0.4 s: x"))
    assert torch_stopped.stopped and "detection trials skipped" in tick.format_report(
        torch_stopped, 0.05
    )
