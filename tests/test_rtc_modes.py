"""The four chunking modes end to end on fake and lockstep clocks: the request a client builds
for each real-time-chunking method, how the served policy reads and honours (or refuses) it,
the latency-aware rollout's ``guided`` and ``trained`` modes, and the end-to-end benchmark's
mode check against what a server declares."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt._rust import ChunkQueue
from cueflow_rt.bench.e2e.options import MODES as E2E_MODES
from cueflow_rt.bench.e2e.options import BenchConfigError
from cueflow_rt.bench.e2e.runner import check_modes
from cueflow_rt.eval.latency import (
    MODES,
    LatencyConfigError,
    LatencySettings,
    PredictorMethod,
    settings_for,
)
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.runtime.rtc_fields import rtc_request
from cueflow_rt.runtime.scheduler import ChunkScheduler, Mode, SchedulerConfig, SchedulerError
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.runtime.spec import ObservationError
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc_predict import RtcRequestError, check_rtc_method, predict_rtc

torch.set_num_threads(1)
H = 16


def planned_queue() -> ChunkQueue:
    queue = ChunkQueue(np.zeros(7, np.float32))
    queue.push(np.repeat(np.arange(H, dtype=np.float32)[:, None], 7, axis=1), 0)
    for _ in range(3):
        queue.pop()
    return queue


@pytest.mark.parametrize("method", [None, "guided", "trained"])
def test_a_request_names_the_method_it_was_configured_with(method: str | None) -> None:
    queue = planned_queue()
    sched = ChunkScheduler(SchedulerConfig(H, 8, Mode.RTC, rtc_method=method))
    request = sched.capture(queue)
    assert ("rtc/method" in request.fields) is (method is not None)
    read = rtc_request(dict(request.fields))  # as the server reads it
    assert read is not None and read.method == method and read.delay_steps == 0


def test_async_and_sync_requests_carry_no_method_and_a_bad_one_is_refused() -> None:
    for mode in (Mode.ASYNC, Mode.SYNC):
        request = ChunkScheduler(SchedulerConfig(H, 8, mode)).capture(planned_queue())
        assert request.fields == {}
        with pytest.raises(SchedulerError, match="rtc_method"):
            SchedulerConfig(H, 8, mode, rtc_method="trained")
    with pytest.raises(SchedulerError, match="rtc_method"):
        SchedulerConfig(H, 8, Mode.RTC, rtc_method="fast")
    leftover = np.zeros((4, 7), np.float32)
    with pytest.raises(ObservationError, match="rtc/method"):
        rtc_request({"rtc/leftover": leftover, "rtc/delay_steps": 1, "rtc/method": 3})


def steered(**config: Any) -> ChunkPredictor:
    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config(**config))
    adapter = CueAdapter(AdapterConfig.for_policy(model.spec, model.config.cue_grid, "per_dim"))
    return ChunkPredictor(model, adapter)


def unsteered(**config: Any) -> ChunkPredictor:
    torch.manual_seed(0)
    return ChunkPredictor(CueflowVLA(tiny_base_config(**config)))


def count_guided(predictor: ChunkPredictor) -> dict[str, int]:
    calls = {"guided": 0}
    original = predictor.sampler._sample_guided

    def counted(*args: Any, **kwargs: Any) -> torch.Tensor:
        calls["guided"] += 1
        return original(*args, **kwargs)  # type: ignore[no-any-return]

    predictor.sampler._sample_guided = counted  # type: ignore[method-assign]
    return calls


def rtc_inputs(predictor: ChunkPredictor) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    c = predictor.base.config
    images = np.zeros((c.num_cameras, 3, c.image_size, c.image_size), np.uint8)
    leftover = np.linspace(-0.2, 0.2, 5 * 7, dtype=np.float32).reshape(5, 7)
    return images, np.zeros(c.state_dim, np.float32), np.zeros(c.cue_grid, np.float32), leftover


def test_a_base_trained_with_prefixes_samples_either_way_on_request() -> None:
    predictor = steered(rtc_prefix_delays=(1.0, 1.0, 1.0))
    calls = count_guided(predictor)
    images, state, cue, leftover = rtc_inputs(predictor)
    args = (predictor, images, state, "give me the red bag", cue, leftover, 2, 4)
    trained = predict_rtc(*args)  # the base's own method: the committed prefix
    assert calls["guided"] == 0
    np.testing.assert_allclose(trained[:2], leftover[:2], atol=1e-5)
    guided = predict_rtc(*args, method="guided")
    assert calls["guided"] == 1 and guided.shape == trained.shape
    assert predict_rtc(*args, method="trained").shape == trained.shape and calls["guided"] == 1


def test_a_base_trained_without_prefixes_refuses_the_trained_method() -> None:
    predictor = steered()
    images, state, cue, leftover = rtc_inputs(predictor)
    with pytest.raises(RtcRequestError, match="committed prefixes"):
        predict_rtc(predictor, images, state, "x", cue, leftover, 2, 4, method="trained")
    with pytest.raises(RtcRequestError, match="unknown"):
        check_rtc_method(predictor, "fast")


def test_the_server_declares_its_methods_and_refuses_one_it_cannot_honour() -> None:
    trained = CueSteeredPolicy(steered(rtc_prefix_delays=(1.0, 2.0)), OfflineBackend())
    assert trained.action_spec.extras["rtc_modes"] == ["guided", "trained"]
    guided = CueSteeredPolicy(steered(), OfflineBackend())
    assert guided.action_spec.extras["rtc_modes"] == ["guided"]
    obs = {
        "observation/images": np.zeros((2, 32, 32, 3), np.uint8),
        "observation/state": np.zeros(7, np.float32),
        "prompt": "give me the red bag",
        "task/id": "never grounded",
        "rtc/leftover": np.zeros((4, 7), np.float32),
        "rtc/delay_steps": np.int64(1),
        "rtc/method": "trained",
    }
    # Refused before System 2 or the task lookup: a bad request costs nothing.
    with pytest.raises(ObservationError, match="committed prefixes"):
        guided.infer(obs)
    with pytest.raises(ObservationError, match="no grounding"):
        trained.infer(obs)


def test_the_latency_modes_map_onto_the_scheduler_and_their_inference_time() -> None:
    assert set(MODES) == {"rtc", "naive", "guided", "trained", "sync"}
    sync = settings_for("sync", 80.0, 25.0, 60.0, 8, 50)
    assert sync.sync and not sync.rtc and sync.infer_ms == 25.0
    naive = settings_for("naive", 80.0, 25.0, 60.0, 8, 50)
    assert not naive.rtc and naive.rtc_method is None and naive.delay_steps == 2
    guided = settings_for("guided", 80.0, 25.0, 60.0, 8, 50)
    assert guided.rtc_method == "guided" and guided.infer_ms == 60.0 and guided.delay_steps == 3
    trained = settings_for("trained", 80.0, 25.0, 60.0, 8, 50)
    assert trained.rtc_method == "trained" and trained.infer_ms == 25.0
    assert settings_for("rtc", 0.0, 25.0, None, 8, 50).rtc_method is None
    with pytest.raises(LatencyConfigError, match="rtc_method"):
        LatencySettings(0.0, rtc=False, rtc_method="trained")


def test_the_latency_rollout_refuses_trained_for_a_base_without_prefixes() -> None:
    method = PredictorMethod(unsteered(rtc_prefix_delays=(1.0, 1.0)))
    method.check_modes(["trained", "guided", "naive", "rtc"])
    with pytest.raises(LatencyConfigError, match="mode trained"):
        PredictorMethod(unsteered()).check_modes(["naive", "trained"])


def test_the_e2e_benchmark_checks_its_modes_against_the_server() -> None:
    assert set(E2E_MODES) == {"rtc", "guided", "trained", "async", "sync"}
    check_modes(E2E_MODES, {"rtc_mode": "trained", "rtc_modes": ["guided", "trained"]})
    check_modes(("rtc", "guided", "sync"), {"rtc_mode": "guided", "rtc_modes": ["guided"]})
    with pytest.raises(BenchConfigError, match="mode trained"):
        check_modes(("sync", "trained"), {"rtc_mode": "guided", "rtc_modes": ["guided"]})
    with pytest.raises(BenchConfigError, match="mode trained"):
        check_modes(("trained",), {"rtc_mode": "guided"})  # a server that lists no methods


def test_the_bridge_negotiates_the_method_from_the_servers_action_spec() -> None:
    from cueflow_rt.bridge.errors import ServerSpecMismatchError
    from cueflow_rt.bridge.server_check import RobotExpectation, check_server
    from cueflow_rt.config import load_arm_profile

    profile = load_arm_profile("piper_emulated")
    trained = CueSteeredPolicy(steered(rtc_prefix_delays=(1.0, 2.0)), OfflineBackend())
    guided = CueSteeredPolicy(steered(), OfflineBackend())
    for policy, default in ((trained, "trained"), (guided, "guided")):
        spec = (policy.action_spec, policy.observation_spec, profile)
        assert check_server(*spec).rtc_mode == default  # no method named: the server's
        assert check_server(*spec, RobotExpectation(rtc_method="guided")).rtc_mode == "guided"
    contract = check_server(trained.action_spec, trained.observation_spec, profile,
                            RobotExpectation(rtc_method="trained"))  # fmt: skip
    assert contract.rtc_mode == "trained"
    with pytest.raises(ServerSpecMismatchError, match="offers \\['guided'\\]"):
        check_server(guided.action_spec, guided.observation_spec, profile,
                     RobotExpectation(rtc_method="trained"))  # fmt: skip


@pytest.mark.parametrize("method", [None, "trained"])
def test_the_bridge_loop_sends_its_method_on_a_fake_clock(method: str | None) -> None:
    from deploy_fakes import harness

    h = harness(chunking="rtc", rtc_method=method)
    h.loop.update()  # the first chunk: nothing planned, a plain request
    h.clock.t += 1 / 15
    h.arm.consume(1)
    h.loop.update()
    first, second = h.link.requests[-2:]
    assert "rtc/leftover" not in first and "rtc/method" not in first
    assert "rtc/leftover" in second and second.get("rtc/method") == method
    with pytest.raises(ValueError, match="rtc_method"):
        harness(chunking="rtc", rtc_method="fast")
