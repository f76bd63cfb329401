"""The latency-aware rollout: the delay is honoured step by step, the leftover handed to RTC is the
plan the robot really has, RTC and naive take their own paths, typed errors, and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
import torch

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.latency import (
    LatencyConfigError,
    LatencySettings,
    PredictorMethod,
    markdown,
    run_latency_episode,
    sweep,
)
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.sim.record import RecordConfig, Recorder
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)
H = 8


@pytest.fixture(scope="module")
def recorder() -> Recorder:
    cfg = tiny_base_config()
    return Recorder(
        PiperKinematics.from_profile("piper"),
        load_arm_profile("piper"),
        RecordConfig(image_size=cfg.image_size, cue_patch=cfg.cue_patch),
    )


def scene(seed: int = 0) -> Scene:
    return build_scene(Setting.I, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())


class Scripted:
    """Chunk n, row i = the start pose with joint 1 offset by 1e-4 * (16 n + i): every executed
    action names its chunk and row. Records what the rollout asked for."""

    def __init__(self) -> None:
        self.start: npt.NDArray[np.float32] | None = None
        self.calls: list[tuple[str, int, int, npt.NDArray[np.float32] | None]] = []
        self.methods: list[str | None] = []  # the method each RTC request named

    def begin(self, scene: Scene, first_frame: object, instruction: str) -> str | None:
        return None

    def _chunk(self, state: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        if self.start is None:
            self.start = state.copy()
        n = len(self.calls) - 1
        out = np.repeat(self.start[None], H, axis=0).astype(np.float32)
        out[:, 0] += 1e-4 * (16 * n + np.arange(H))
        return out

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        self.calls.append(("plain", -1, -1, None))
        return self._chunk(state)

    def chunk_rtc(
        self,
        images: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        leftover: npt.NDArray[np.float32],
        delay_steps: int,
        execution_horizon: int,
        method: str | None = None,
    ) -> npt.NDArray[np.float32]:
        self.calls.append(("rtc", delay_steps, execution_horizon, leftover.copy()))
        self.methods.append(method)
        return self._chunk(state)


def test_delay_in_steps_and_launch_spacing() -> None:
    assert LatencySettings(0.0, infer_ms=0.0).delay_steps == 0
    assert LatencySettings(0.0, infer_ms=25.0).delay_steps == 1  # any delay costs a step
    assert LatencySettings(80.0, infer_ms=25.0).delay_steps == 2  # 105 ms / 66.7 ms
    assert LatencySettings(300.0, infer_ms=25.0).delay_steps == 5
    # The scheduler's rule: the next observation s - d steps after one, never sooner than d
    # (one inference in flight), so a chunk runs up to its row s.
    assert LatencySettings(80.0, execution_horizon=6).launch_every(8) == 4
    assert LatencySettings(80.0, execution_horizon=4).launch_every(8) == 2
    assert LatencySettings(80.0, execution_horizon=1).launch_every(8) == 2  # never below d
    assert LatencySettings(0.0, infer_ms=60.0, execution_horizon=9).launch_every(16) == 8
    assert LatencySettings(0.0, infer_ms=0.0, execution_horizon=4).launch_every(8) == 4
    assert LatencySettings(80.0, execution_horizon=8).launch_every(8) == 6
    with pytest.raises(LatencyConfigError, match="d <= H / 2"):
        LatencySettings(300.0).launch_every(8)  # d = 5 > 4
    assert LatencySettings(300.0, rtc=False).launch_every(8) == 5
    with pytest.raises(LatencyConfigError, match="longer than H"):
        LatencySettings(0.0, execution_horizon=9).launch_every(8)
    with pytest.raises(LatencyConfigError, match="whole horizon"):
        LatencySettings(600.0, rtc=False).launch_every(8)
    with pytest.raises(LatencyConfigError):
        LatencySettings(-1.0)
    with pytest.raises(LatencyConfigError):
        LatencySettings(float("nan"))


@pytest.mark.parametrize("rtc", [True, False])
def test_the_delay_is_honoured_and_the_leftover_is_the_plan(recorder: Recorder, rtc: bool) -> None:
    method = Scripted()
    # s = 6 and d = 2: observations s - d = 4 steps apart.
    settings = LatencySettings(80.0, infer_ms=25.0, rtc=rtc, execution_horizon=6, max_steps=14)
    d, s = settings.delay_steps, settings.launch_every(H)
    assert (d, s) == (2, 4)
    kept: list[npt.NDArray[np.float32]] = []
    ep = run_latency_episode(
        scene(), method, recorder, "give me the black bag", settings, horizon=H, keep_chunks=kept
    )
    assert ep.steps == 14 and ep.delay_steps == 2 and ep.launch_every == 4
    assert ep.launches == [0, 4, 8, 12] and ep.chunks == 4
    # Nothing to execute until the first chunk arrives d steps after its observation.
    assert ep.executed[:d] == [(0, -1, -1), (1, -1, -1)] and ep.idle_steps == d
    # Then chunk n's rows from d on, d steps after each launch: the delay in the executed actions.
    expected = [(k, (k - d) // s, d + (k - d) % s) for k in range(d, 14)]
    assert ep.executed[d:] == expected
    assert ep.underruns == 0
    kinds = [c[0] for c in method.calls]
    # The first chunk has nothing to inpaint (nothing is planned yet): a plain one.
    assert kinds == (["plain"] + ["rtc"] * (ep.chunks - 1) if rtc else ["plain"] * ep.chunks)
    assert ep.rtc_chunks == (ep.chunks - 1 if rtc else 0)
    if rtc:
        # Each RTC request gets d, and s = the steps since the previous launch, and the leftover
        # the robot has at that step: the previous chunk's rows from s on.
        for n in range(1, ep.chunks):
            _, delay, horizon, leftover = method.calls[n]
            assert (delay, horizon) == (2, 4) and leftover is not None
            np.testing.assert_array_equal(leftover, kept[n - 1][s:])


def test_sync_holds_while_a_chunk_is_computed_then_runs_its_first_s_rows(
    recorder: Recorder,
) -> None:
    method = Scripted()
    settings = LatencySettings(80.0, infer_ms=25.0, rtc=False, sync=True, execution_horizon=4,
                               max_steps=18)  # fmt: skip
    d = settings.delay_steps
    assert d == 2 and settings.launch_every(H) == 6  # hold d, then s rows
    ep = run_latency_episode(
        scene(), method, recorder, "give me the black bag", settings, horizon=H
    )
    assert ep.launches == [0, 6, 12] and ep.stale_dropped == 0
    hold = [(k, -1, -1) for k in range(2)]
    expected = []
    for n in range(3):  # each chunk: d held steps, then its rows 0..s-1, none of them stale
        expected += [(6 * n + k, -1, -1) for k, _ in enumerate(hold)]
        expected += [(6 * n + d + i, n, i) for i in range(4)]
    assert ep.executed == expected
    # A delay past the horizon is no error for sync: nothing is ever stale.
    assert LatencySettings(600.0, rtc=False, sync=True).launch_every(8) == 8 + 10
    with pytest.raises(LatencyConfigError, match="sync"):
        LatencySettings(0.0, rtc=True, sync=True)


def test_without_a_delay_the_chunk_runs_from_its_first_row(recorder: Recorder) -> None:
    method = Scripted()
    settings = LatencySettings(0.0, infer_ms=0.0, rtc=False, execution_horizon=4, max_steps=8)
    ep = run_latency_episode(
        scene(), method, recorder, "give me the black bag", settings, horizon=H
    )
    assert ep.executed == [(k, k // 4, k % 4) for k in range(8)]
    assert ep.idle_steps == 0 and ep.stale_dropped == 0


def tiny_predictor() -> ChunkPredictor:
    torch.manual_seed(0)
    return ChunkPredictor(CueflowVLA(tiny_base_config()))


def test_a_tiny_policy_takes_the_rtc_path(
    recorder: Recorder, monkeypatch: pytest.MonkeyPatch
) -> None:
    predictor = tiny_predictor()
    seen: list[object] = []
    original = predictor.sampler.sample

    def spy(*args: object, **kwargs: object) -> torch.Tensor:
        seen.append(kwargs.get("rtc", args[5] if len(args) > 5 else None))
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(predictor.sampler, "sample", spy)
    method = PredictorMethod(predictor)
    for rtc in (True, False):
        seen.clear()
        settings = LatencySettings(80.0, rtc=rtc, execution_horizon=6, max_steps=10)
        ep = run_latency_episode(
            scene(1), method, recorder, "give me the black bag", settings, horizon=H
        )
        assert ep.outcome is not None and ep.chunks == 3 == len(seen)
        if rtc:  # the first chunk is plain (nothing planned), the others guided with d = 2
            assert method.rtc_calls == 2 and ep.rtc_chunks == 2 and seen[0] is None
            assert all(r is not None and r.delay_steps == 2 for r in seen[1:])  # type: ignore[attr-defined]
        else:
            assert all(r is None for r in seen) and ep.rtc_chunks == 0
        assert [e[1] for e in ep.executed[:2]] == [-1, -1]  # the first chunk is 2 steps late


def test_sweep_report_and_cli(recorder: Recorder, tmp_path: Path) -> None:
    method = Scripted()
    report = sweep(
        method, recorder, horizon=H, setting="I", delays_ms=[0.0, 80.0], modes=["rtc", "naive"],
        episodes=1, execution_horizon=4, max_steps=6,
    )  # fmt: skip
    cells = report["cells"]
    assert isinstance(cells, list) and len(cells) == 4
    assert [(c["mode"], c["round_trip_ms"], c["delay_steps"]) for c in cells] == [
        ("rtc", 0.0, 1), ("rtc", 80.0, 2), ("naive", 0.0, 1), ("naive", 80.0, 2),
    ]  # fmt: skip
    assert all(c["trials"] == 1 and len(c["outcomes"]) == 1 for c in cells)
    assert "| rtc | 80 | 2 |" in markdown(report)
    with pytest.raises(LatencyConfigError):
        sweep(method, recorder, horizon=H, setting="I", delays_ms=[0.0], modes=["fast"], episodes=1)
    with pytest.raises(LatencyConfigError, match="d <= H / 2"):
        sweep(
            method, recorder, horizon=H, setting="I", delays_ms=[300.0], modes=["rtc"], episodes=1
        )

    from cueflow_rt import cli
    from cueflow_rt.policy.checkpoint import save_base

    save_base(tmp_path / "base", tiny_predictor().base)
    argv = ["bench", "latency-success", "--base", str(tmp_path / "base"), "--delays-ms", "0,80",
            "--episodes", "1", "--max-steps", "5", "--out", str(tmp_path / "out")]  # fmt: skip
    assert cli.main(argv) == 0
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert saved["horizon"] == H and len(saved["cells"]) == 4
    assert (tmp_path / "out" / "table.md").read_text().startswith("Delivery success")


@pytest.mark.parametrize("method", ["guided", "trained"])
def test_a_named_method_reaches_every_rtc_request(recorder: Recorder, method: str) -> None:
    scripted = Scripted()
    settings = LatencySettings(80.0, rtc=True, execution_horizon=6, max_steps=14, rtc_method=method)
    ep = run_latency_episode(scene(), scripted, recorder, "give me the black bag", settings,
                             horizon=H)  # fmt: skip
    assert ep.rtc_chunks == ep.chunks - 1 > 0
    assert scripted.methods == [method] * ep.rtc_chunks


def test_trained_mode_samples_with_the_prefix_and_guided_mode_with_guidance(
    recorder: Recorder,
) -> None:
    torch.manual_seed(0)
    predictor = ChunkPredictor(CueflowVLA(tiny_base_config(rtc_prefix_delays=(1.0, 1.0, 1.0))))
    guided_calls = {"n": 0}
    original = predictor.sampler._sample_guided

    def counted(*args: object, **kwargs: object) -> torch.Tensor:
        guided_calls["n"] += 1
        return original(*args, **kwargs)  # type: ignore[arg-type]

    predictor.sampler._sample_guided = counted  # type: ignore[method-assign]
    method = PredictorMethod(predictor)
    for mode, expect_guided in (("trained", False), ("guided", True)):
        guided_calls["n"] = 0
        settings = LatencySettings(80.0, rtc=True, execution_horizon=6, max_steps=10,
                                   rtc_method=mode)  # fmt: skip
        ep = run_latency_episode(scene(1), method, recorder, "give me the black bag", settings,
                                 horizon=H)  # fmt: skip
        assert ep.rtc_chunks == 2
        assert guided_calls["n"] == (ep.rtc_chunks if expect_guided else 0)
