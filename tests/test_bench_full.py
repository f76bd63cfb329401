"""The end-to-end benchmark's pieces without the processes: underrun counting on constructed
queues, the inference loop's modes against a fake server and a fast consumer, the report's
structure, and typed errors for bad options. No timing is asserted."""

from __future__ import annotations

import itertools
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cueflow_rt._rust import ChunkQueue
from cueflow_rt.bench import e2e
from cueflow_rt.runtime.scheduler import rtc_execution_horizon


def test_underruns_are_counted_from_the_queue_on_a_constructed_case() -> None:
    q = ChunkQueue(np.zeros(7, np.float32))
    q.sample(2.0)  # before any chunk: idle, not late
    before = q.stats()
    q.push(np.ones((3, 7), np.float32), q.next_step)  # plans steps 3, 4, 5
    q.sample(10.0)  # steps 3..10 pass: 3 executed, 5 with nothing planned
    counts = e2e.queue_counts(before, q.stats())
    assert counts["steps_consumed"] == 8
    assert counts["steps_executed"] == 3 and counts["underruns"] == 5
    assert counts["idle_steps"] == 0 and counts["chunks_accepted"] == 1
    # A late chunk: observed at step 11, it arrives after steps 11 and 12 ran with nothing
    # planned (2 underruns, its first 2 rows stale); it plans 13 and 14; 15 is late again.
    before = q.stats()
    k_obs = q.next_step
    q.sample(12.0)
    result = q.push(np.full((4, 7), 2.0, np.float32), k_obs)
    assert (k_obs, result.delay_steps) == (11, 2)
    q.sample(15.0)
    counts = e2e.queue_counts(before, q.stats())
    assert counts["underruns"] == 3 and counts["stale_steps_dropped"] == 2
    assert counts["steps_executed"] == 2


def test_underrun_gaps_of_a_pop_sequence() -> None:
    q = ChunkQueue(np.zeros(7, np.float32))
    q.push(np.ones((2, 7), np.float32), 0)
    statuses = [q.pop().status for _ in range(5)]
    q.push(np.ones((1, 7), np.float32), q.next_step)
    statuses += [q.pop().status for _ in range(3)]
    assert statuses == ["executed"] * 2 + ["underrun"] * 3 + ["executed"] + ["underrun"] * 2
    assert e2e.underrun_gaps(statuses) == {"underruns": 5, "max_gap": 3}
    assert q.stats().underruns == 5 and q.stats().max_gap == 3


class FakeBridge:
    """What the inference loop uses of the bridge, over a real queue a thread consumes fast."""

    def __init__(self, steps_per_s: float) -> None:
        self.queue = ChunkQueue(np.zeros(7, np.float32))
        self._stop = threading.Event()
        self._rate = steps_per_s
        self._thread = threading.Thread(target=self._consume, daemon=True)

    def _consume(self) -> None:
        t0 = time.perf_counter()
        while not self._stop.is_set():
            self.queue.sample((time.perf_counter() - t0) * self._rate)
            time.sleep(0.002)

    def push_chunk(self, chunk: np.ndarray, k_obs: int) -> Any:
        return self.queue.push(np.asarray(chunk, np.float32), k_obs)

    def __enter__(self) -> FakeBridge:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)


def run_loop(mode: str, chunks: int = 4) -> tuple[e2e.Segment, list[dict[str, Any]]]:
    sent: list[dict[str, Any]] = []

    def infer(obs: dict[str, Any]) -> dict[str, Any]:
        sent.append(obs)
        return {
            "actions": np.full((8, 7), 0.01 * len(sent), np.float32),
            "server_timing": {"infer_ms": 1.0},
            "rtc": "rtc/leftover" in obs,
        }

    seg = e2e.Segment(0.0, mode)
    with FakeBridge(steps_per_s=15.0) as bridge:
        loop = e2e.InferenceLoop(
            infer, bridge, {"prompt": "x"}, mode=mode, rtt_s=0.0, horizon=8,
            execution_horizon=3, segment=seg,
        )  # fmt: skip
        thread = threading.Thread(target=loop.run, daemon=True)
        thread.start()
        deadline = time.monotonic() + 120  # generous: the machine may be loaded
        while len(seg.chunks) < chunks and time.monotonic() < deadline:
            time.sleep(0.01)
        loop.stop.set()
        thread.join(30)
    assert len(seg.chunks) >= chunks
    return seg, sent


def test_rtc_mode_sends_the_leftover_and_the_measured_delay() -> None:
    seg, sent = run_loop("rtc")
    assert "rtc/leftover" not in sent[0]  # nothing planned yet: nothing to inpaint
    assert not seg.chunks[0].rtc and seg.chunks[0].rtc_delay == -1
    guided = [(i, o) for i, o in enumerate(sent) if "rtc/leftover" in o]
    assert guided  # an 8-step chunk lasts 0.53 s at 15 Hz: later requests find a plan
    for i, obs in guided:
        # The bridge's fields (the one scheduler): padded to H, its real rows, d and s.
        leftover = obs["rtc/leftover"]
        assert leftover.dtype == np.float32 and leftover.shape == (8, 7)
        real = int(obs["rtc/real_steps"])
        assert 1 <= real <= 8
        np.testing.assert_array_equal(
            leftover[real:], np.repeat(leftover[real - 1 : real], 8 - real, 0)
        )
        measured = max(c.delay_steps for c in seg.chunks[:i])  # what had been measured
        assert obs["rtc/delay_steps"] == min(measured, 8 // 2)  # RTC needs d <= H / 2
        d = int(obs["rtc/delay_steps"])
        assert obs["rtc/execution_horizon"] == rtc_execution_horizon(8, real, d)
        assert obs["observation/state"].shape == (7,)
    assert all(c.rtc == (c.rtc_delay >= 0) for c in seg.chunks)
    stamps = [c.k_obs for c in seg.chunks]
    assert stamps == sorted(stamps)  # observations stamped on the queue's axis, in order


def test_async_mode_sends_plain_observations_and_sync_truncates() -> None:
    seg, sent = run_loop("async")
    assert not any("rtc/leftover" in o for o in sent)
    assert all(not c.rtc and c.rtc_delay == -1 for c in seg.chunks)
    seg, sent = run_loop("sync")
    # Synchronous chunking: 3 steps per chunk, the next observation once they have all run.
    starts = [c.k_obs for c in seg.chunks]
    assert all(b - a >= 3 for a, b in itertools.pairwise(starts))


def synthetic_results() -> e2e.E2EResult:
    segments = []
    for mode in ("rtc", "sync"):
        seg = e2e.Segment(40.0, mode)
        for i in range(5):
            seg.chunks.append(
                e2e.ChunkRecord(i, 0.05 + 0.01 * i, 20.0, 1, "accepted", mode == "rtc", 1)
            )
        for i in range(100):
            seg.tick_start.add(0.005 * i + (0.0002 if i % 10 == 0 else 0.0))
            seg.tick_work.add(0.0001)
        seg.queue = {"underruns": 0 if mode == "rtc" else 7, "stale_steps_dropped": 5}
        segments.append(seg)
    probes = e2e.ArmProbes()
    probes.series["codec"].add(2e-6)
    return e2e.E2EResult(
        options={"cycles": 100, "bus": "virtual"},
        machine=e2e.Machine(2, (1.0, 1.0, 1.0)),
        period_ms=1000 / 15,
        info=e2e.RunInfo(scheduling="SCHED_OTHER", horizon=16),
        configs=tuple(e2e.summarize(s, 100) for s in segments),
        components_us={
            "sampling_steered": e2e.percentiles([1e-3, 2e-3], 1e6),
            **probes.summary(),
        },
        raw=e2e.RawSeries(
            latency_ms={f"{s.mode}@40": [c.latency_s * 1e3 for c in s.chunks] for s in segments},
            jitter_us={f"{s.mode}@40": [10.0, 200.0] for s in segments},
        ),
    )


def test_report_structure_table_and_plots(tmp_path: Path) -> None:
    results = synthetic_results()
    rtc, sync = results.configs
    assert rtc.chunks == 5 and rtc.chunks_rtc == 5 and sync.chunks_rtc == 0
    assert rtc.deadline_misses == 3  # 70, 80, 90 ms > 66.7 ms
    assert rtc.underruns == 0 and sync.underruns == 7
    assert rtc.tick_jitter_us["n"] == 99
    assert rtc.tick_jitter_us["max"] == pytest.approx(200.0, abs=1e-6)
    assert results.components_us["codec"]["n"] == 1
    assert results.components_us["limits"]["n"] == 0  # nothing timed: NaN, shown as "-"
    table = e2e.write_outputs(results, tmp_path / "out")
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert "_raw" not in saved and len(saved["configs"]) == 2
    assert set(saved["configs"][0]) >= {
        "rtt_ms", "mode", "chunks", "latency_ms", "deadline_misses", "underruns",
        "tick_jitter_us", "tick_work_us", "server_infer_ms", "queue", "estops",
    }  # fmt: skip
    assert (tmp_path / "out" / "table.md").read_text() == table
    assert "| 40 | rtc | 5 (5, 0) |" in table and "| limits | 0 | - |" in table
    assert "40 ms, rtc: 0 steps with nothing planned (underruns + idle) (0): met" in table
    assert "| 7 (+0) |" in table  # sync's underruns, no idle steps
    assert rtc.boundary_jerk is not None
    assert rtc.boundary_jerk["n"] == 0  # no chunk was accepted into a plan: nothing read
    assert "| - / - (-) | - |" in table
    assert e2e.main(["--render", str(tmp_path / "out")]) == 0  # from the saved files alone
    # Read back and written again, the saved run is unchanged.
    assert json.loads((tmp_path / "out" / "results.json").read_text()) == saved
    assert (tmp_path / "out" / "table.md").read_text() == table
    for png in ("latency_hist.png", "tick_jitter_hist.png"):
        assert (tmp_path / "out" / png).stat().st_size > 0


def test_a_run_saved_by_an_earlier_version_renders_and_is_written_back_unchanged(
    tmp_path: Path,
) -> None:
    saved = synthetic_results().to_json()
    info = saved["info"]
    configs = saved["configs"]
    assert isinstance(info, dict) and isinstance(configs, list)
    info["execution_horizon_sync"] = 3  # a key this version no longer records
    for config in configs:  # saved before jerk was measured
        del config["boundary_jerk"], config["interior_jerk_max"]
    (tmp_path / "results.json").write_text(json.dumps(saved))
    (tmp_path / "raw.json").write_text(json.dumps(synthetic_results().raw.to_json()))
    before = json.loads((tmp_path / "results.json").read_text())  # NaN as json's one constant
    assert e2e.main(["--render", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text()) == before
    assert (
        before["info"]["execution_horizon_sync"] == 3
        and "boundary_jerk" not in before["configs"][0]
    )
    assert "| - | - |" in (tmp_path / "table.md").read_text()  # no jerk figures to show


def test_saved_results_the_report_cannot_read_are_typed_errors() -> None:
    saved = synthetic_results().to_json()
    raw = synthetic_results().raw.to_json()
    with pytest.raises(e2e.BenchResultError):
        e2e.E2EResult.from_json({k: v for k, v in saved.items() if k != "machine"}, raw)
    configs = saved["configs"]
    assert isinstance(configs, list)
    configs[0]["latency"] = {}  # a key no configuration has
    with pytest.raises(e2e.BenchResultError):
        e2e.E2EResult.from_json(saved, raw)
    del configs[0]["latency"], configs[0]["chunks"]
    with pytest.raises(e2e.BenchResultError):
        e2e.E2EResult.from_json(saved, raw)


def test_bad_options_are_typed_errors() -> None:
    with pytest.raises(e2e.BenchConfigError):
        e2e.Options(cycles=0).check()
    with pytest.raises(e2e.BenchConfigError):
        e2e.Options(rtt_ms=(-5.0,)).check()
    with pytest.raises(e2e.BenchConfigError):
        e2e.Options(modes=("fast",)).check()
    with pytest.raises(e2e.BenchConfigError):
        e2e.Options(adapter=Path("a")).check()
    with pytest.raises(SystemExit):
        e2e.main(["--cycles", "0", "--bus", "virtual"])


def test_trained_and_guided_modes_name_their_method_and_record_the_plan() -> None:
    for mode in ("trained", "guided"):
        seg, sent = run_loop(mode)
        with_leftover = [o for o in sent if "rtc/leftover" in o]
        assert with_leftover and all(o["rtc/method"] == mode for o in with_leftover)
        assert not any("rtc/method" in o for o in sent if "rtc/leftover" not in o)
        accepted = [c for c in seg.chunks if c.status == "accepted"]
        assert len(seg.plan.boundaries) == len(accepted)
    seg, sent = run_loop("rtc")  # the server's declared method: none named
    assert not any("rtc/method" in o for o in sent)
