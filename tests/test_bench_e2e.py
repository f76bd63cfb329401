"""The end-to-end benchmark runs for real (server process, bridge tick, in-process emulator on the
virtual bus, tiny model) and reports every configuration (no timing is asserted)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cueflow_rt.bench import e2e
from cueflow_rt.bench.e2e import processes as e2e_processes


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::ResourceWarning")
def test_e2e_benchmark_runs_every_configuration(tmp_path: Path) -> None:
    options = e2e.Options(
        cycles=8, rtt_ms=(0.0, 40.0), modes=("rtc", "sync"), tiny=True, bus="virtual",
        sched="other", component_reps=1, warmup_chunks=1, flow_steps=3,
    )  # fmt: skip
    results = e2e.run(options)
    split = e2e_processes.cpu_split()
    assert results.info.cpus == ("shared" if split is None else
                                 f"split: server on {sorted(split[0])}, robot side on "
                                 f"{sorted(split[1])}")  # fmt: skip
    assert results.to_json()["info"]["cpus"] == results.info.cpus  # saved in results.json
    assert results.info.flow_steps == 3  # as the server declares it
    grounding = results.info.grounding
    assert grounding is not None and grounding["status"] == "ready"  # System 2 once, at start
    configs = results.configs
    expected = [(0.0, "rtc"), (0.0, "sync"), (40.0, "rtc"), (40.0, "sync")]
    aborted = results.info.aborted  # an e-stop that could not be recovered: a result
    if aborted is None:
        assert [(c.rtt_ms, c.mode) for c in configs] == expected, results.info
    else:
        assert isinstance(aborted, str) and len(configs) <= len(expected)
    for c in configs:
        assert c.cycles == 8 and 0 <= c.deadline_misses <= c.chunks
        # RTC requests (those that found a plan to inpaint) took the server's RTC path; no
        # synchronous one did.
        assert c.chunks_rtc <= c.chunks if c.mode == "rtc" else c.chunks_rtc == 0
        assert c.underruns >= 0 and c.tick_jitter_us["n"] > 0
        if c.mode == "sync":  # stamped at arrival: the arm held, none of its rows is stale
            assert c.queue.get("stale_steps_dropped", 0) == 0
        if c.chunks:
            lat = c.latency_ms
            assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert set(results.components_us) >= {
        "grounding_system2", "prefix_encoding", "sampling_unsteered", "sampling_steered",
        "sampling_steered_rtc", "sampling_steered_committed", "rust_integrator", "queue_sample",
        "queue_push", "limits", "ruckig", "codec", "bus_send_tick",
    }  # fmt: skip
    assert results.components_us["ruckig"]["n"] > 0  # timed inside the live ticks
    table = e2e.write_outputs(results, tmp_path)
    assert (tmp_path / "results.json").exists() and "| component |" in table
    if configs:
        assert "| 0 | rtc |" in table
    assert "3 flow steps" in table


def test_the_cpu_split_gives_the_server_one_cpu_and_the_robot_side_the_rest() -> None:
    split = e2e_processes.cpu_split()
    import os

    cpus = os.sched_getaffinity(0)
    if len(cpus) < 2:
        assert split is None
        return
    assert split is not None
    server, robot = split
    assert len(server) == 1 and server | robot == cpus and not server & robot
    with pytest.raises(e2e.BenchConfigError, match="--cpus"):
        e2e.Options(cpus="half").check()
    with pytest.raises(e2e.BenchConfigError, match="--flow-steps"):
        e2e.Options(flow_steps=0).check()


def test_the_component_timings_sample_with_the_served_flow_steps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from cueflow_rt.bench.e2e.components import policy_components
    from cueflow_rt.steer.sampling import SteeredSampler

    asked: list[int | None] = []
    original = SteeredSampler.sample

    def recorded(self: SteeredSampler, obs: Any, cue: Any, noise: Any, n: Any = None, *a: Any,
                 **k: Any) -> Any:  # fmt: skip
        asked.append(n)
        return original(self, obs, cue, noise, n, *a, **k)

    monkeypatch.setattr(SteeredSampler, "sample", recorded)
    options = e2e.Options(tiny=True, flow_steps=3, component_reps=1)
    timings = policy_components(options)
    assert timings["sampling_steered_committed"]["n"] == 1
    assert asked and set(asked) == {3}


def test_the_server_compiles_its_expert_when_asked(capsys: pytest.CaptureFixture[str]) -> None:
    from cueflow_rt.bench.e2e.report import _compiled
    from cueflow_rt.bench.e2e_server import main as server_main

    assert "--compile" in e2e_processes.server_command(e2e.Options(tiny=True, compile_expert=True))
    assert "--compile" not in e2e_processes.server_command(e2e.Options(tiny=True))
    with pytest.raises(SystemExit):  # the server's parser knows the flag the command passes
        server_main(["--help"])
    assert "--compile" in capsys.readouterr().out
    assert _compiled(True) == " (compiled expert)" and _compiled(None) == ""
