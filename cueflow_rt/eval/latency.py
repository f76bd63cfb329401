"""Delivery success against an injected round trip: a latency-aware closed-loop rollout.

``cueflow bench latency-success --base CKPT [--adapter CKPT] --delays-ms 0,80,300
--episodes N --setting I --out DIR``

The world keeps stepping at the action rate while an inference is in flight. An observation taken
at step ``k`` (``k`` steps executed) yields a chunk that arrives ``d = ceil((round trip +
inference) / period)`` steps later, i.e. before step ``k + d`` runs; steps ``k .. k + d - 1`` run
from the plan the robot already had (or hold, at the start). When to observe, the stamp and the
real-time-chunking request come from the bridge's own
:class:`~cueflow_rt.runtime.scheduler.ChunkScheduler` on this lockstep clock: one inference in
flight, the next observation ``s - d`` steps after an accepted chunk's (``s`` is
``--execution-horizon``; never sooner than the reply). The plan lives in the runtime's
:class:`~cueflow_rt._rust.ChunkQueue` (replace policy), so stale steps are dropped by the same
code as on the robot.

* ``rtc``: real-time chunking: the chunk is sampled with the predictor's guided sampling
  (:func:`~cueflow_rt.steer.rtc_predict.predict_rtc`) onto the leftover, delay and execution
  horizon of the scheduler's request, read back as the server reads them
  (:func:`~cueflow_rt.runtime.rtc_fields.rtc_request`). Where nothing is planned (the first chunk
  of an episode, or after the plan ran out) the chunk is a plain one: there is nothing to inpaint.
* ``guided``: as ``rtc``, always with inference-time guidance (a vector-Jacobian product per flow
  step), whatever the base was trained for.
* ``trained``: training-time real-time chunking: the leftover's first ``d`` rows are the clean
  prefix (flow time 0 there) of a base trained with committed prefixes
  (``BaseConfig.rtc_prefix_delays``), no guidance; refused for a base trained without them.
* ``naive``: the plain chunk replaces the plan; its first ``d`` actions are stale and dropped.
* ``sync``: synchronous chunking (openpi's ActionChunkBroker): observe once the plan has run
  out, hold while the chunk is computed, then execute its first ``s`` rows.

The inference time is a parameter (``--infer-ms``, default 25 ms: ``cueflow bench policy``'s
chunk p50 on one thread; ``--guided-infer-ms`` for the ``guided`` cells, whose guidance costs
more), not measured here, so runs are reproducible. Each episode records
which chunk and which of its rows every executed step came from.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, cast

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import ChunkQueue, CueflowError
from cueflow_rt.noise_scale import (
    add_chunk_samples_argument,
    add_noise_seed_argument,
    episode_noise_seed,
    noise_scale_arg,
)
from cueflow_rt.runtime.rtc_fields import rtc_request
from cueflow_rt.runtime.scheduler import (
    RTC_METHODS,
    Arrival,
    ChunkScheduler,
    Mode,
    Request,
    SchedulerConfig,
    steady_spacing,
)
from cueflow_rt.sim.record import Recorder, record_config_for
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene
from cueflow_rt.sim.world import SimWorld

MODES = ("rtc", "naive", "guided", "trained", "sync")
# Per mode: whether requests carry real-time chunking, and the method they name (None: the
# base's own, what its server would declare).
MODE_RTC: dict[str, tuple[bool, str | None]] = {
    "rtc": (True, None),
    "naive": (False, None),
    "guided": (True, "guided"),
    "trained": (True, "trained"),
    "sync": (False, None),
}


class LatencyConfigError(CueflowError, ValueError):
    """A delay, horizon or mode the latency-aware rollout cannot honour."""


@dataclass(frozen=True)
class LatencySettings:
    round_trip_ms: float  # the injected network round trip
    infer_ms: float = 25.0  # inference time assumed per chunk
    rtc: bool = True
    execution_horizon: int = 8  # s: the next observation goes out s - d steps after one
    action_hz: float = 15.0
    max_steps: int = 400
    rtc_method: str | None = None  # "guided" or "trained" (rtc only); None: the base's
    sync: bool = False  # synchronous chunking (no rtc): observe when the plan ran out

    def __post_init__(self) -> None:
        if self.sync and self.rtc:
            raise LatencyConfigError("sync chunking carries no real-time chunking")
        if self.rtc_method is not None and (not self.rtc or self.rtc_method not in RTC_METHODS):
            raise LatencyConfigError(f"rtc_method is one of {RTC_METHODS} with rtc on, "
                                     f"got {self.rtc_method!r}")  # fmt: skip
        for name in ("round_trip_ms", "infer_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LatencyConfigError(f"{name} must be finite and >= 0, got {value}")
        if self.execution_horizon < 1 or self.max_steps < 1 or not self.action_hz > 0:
            raise LatencyConfigError("execution_horizon and max_steps >= 1, action_hz > 0")

    @property
    def delay_steps(self) -> int:
        """Steps that run from the old plan while a chunk is computed and sent."""
        period_ms = 1e3 / self.action_hz
        return math.ceil((self.round_trip_ms + self.infer_ms) / period_ms - 1e-9)

    def launch_every(self, horizon: int) -> int:
        """Steps between observations under the scheduler's rule with this constant delay:
        ``s - d``, never below ``d`` (one inference in flight)."""
        d = self.delay_steps
        if self.sync:
            return self.execution_horizon + d  # hold d steps, then execute s rows
        if d >= horizon:
            raise LatencyConfigError(
                f"a delay of {d} steps is the whole horizon ({horizon}): every chunk is stale"
            )
        if self.rtc and 2 * d > horizon:
            raise LatencyConfigError(
                f"real-time chunking needs d <= H / 2; d = {d} steps, H = {horizon}"
            )
        if self.execution_horizon > horizon:
            raise LatencyConfigError(
                f"the execution horizon {self.execution_horizon} is longer than H = {horizon}"
            )
        return steady_spacing(self.execution_horizon, d)


class LatencyMethod(Protocol):
    """A method under a delay: a plain chunk, or one inpainted onto the robot's plan."""

    def begin(
        self, scene: Scene, first_frame: npt.NDArray[np.uint8], instruction: str
    ) -> str | None: ...

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]: ...

    def chunk_rtc(
        self,
        images: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        leftover: npt.NDArray[np.float32],
        delay_steps: int,
        execution_horizon: int,
        method: str | None = None,
    ) -> npt.NDArray[np.float32]: ...


class PredictorMethod:
    """The built-in policy: System 2 once from the first frame when there is an adapter (Ours),
    else the raw instruction as the base's prompt (Base)."""

    def __init__(
        self, predictor: object, backend: object | None = None, noise_seed: int | None = None
    ) -> None:
        """``noise_seed``: the predictor's seed at each episode's start; None: the scene's seed
        (one integer gives every episode the same noise sequence, docs/eval.md)."""
        from cueflow_rt.steer.predictor import ChunkPredictor

        if not isinstance(predictor, ChunkPredictor):
            raise TypeError("PredictorMethod takes a ChunkPredictor")
        if predictor.adapter is not None and backend is None:
            raise LatencyConfigError("a steered method needs a System 2 backend for its cue")
        self.predictor = predictor
        self.backend = backend
        self.noise_seed = noise_seed
        self.prompt = ""
        self.cue: npt.NDArray[np.float32] | None = None
        self.rtc_calls = 0
        self.plain_calls = 0

    def begin(
        self, scene: Scene, first_frame: npt.NDArray[np.uint8], instruction: str
    ) -> str | None:
        from cueflow_rt.grounding.system2 import NoCue, ground_instruction
        from cueflow_rt.grounding.types import GroundingBackend
        from cueflow_rt.steer.adapter import cue_config_for

        self.predictor.seed = episode_noise_seed(self.noise_seed, scene.seed)
        self.predictor.reset()
        if self.predictor.adapter is None:
            self.prompt, self.cue = instruction, None
            return None
        assert self.backend is not None
        config = self.predictor.base.config
        transform = config.image_transform(first_frame.shape[1], first_frame.shape[0])
        backend = cast(GroundingBackend, self.backend)
        cue_config = cue_config_for(self.predictor.adapter)
        result = ground_instruction(first_frame, instruction, backend, transform, cue_config)
        if isinstance(result, NoCue):
            return f"{result.kind.value}: {result.reason}"
        self.prompt, self.cue = result.prompt, np.asarray(result.cue, dtype=np.float32)
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        self.plain_calls += 1
        return self.predictor.predict(images, state, self.prompt, self.cue)

    def chunk_rtc(
        self,
        images: npt.NDArray[np.uint8],
        state: npt.NDArray[np.float32],
        leftover: npt.NDArray[np.float32],
        delay_steps: int,
        execution_horizon: int,
        method: str | None = None,
    ) -> npt.NDArray[np.float32]:
        from cueflow_rt.steer.rtc_predict import predict_rtc

        self.rtc_calls += 1
        return predict_rtc(
            self.predictor,
            images,
            state,
            self.prompt,
            self.cue,
            leftover,
            delay_steps,
            execution_horizon,
            method=method,
        )

    def check_modes(self, modes: list[str]) -> None:
        """LatencyConfigError when a mode names a method this base cannot sample with."""
        from cueflow_rt.steer.rtc_predict import RtcRequestError, check_rtc_method

        for mode in modes:
            method = MODE_RTC.get(mode, (False, None))[1]
            if method is not None:
                try:
                    check_rtc_method(self.predictor, method)
                except RtcRequestError as error:
                    raise LatencyConfigError(f"mode {mode}: {error}") from error


@dataclass
class LatencyEpisode:
    outcome: Outcome | None  # None: refused before moving
    steps: int
    chunks: int
    rtc_chunks: int
    delay_steps: int
    launch_every: int
    underruns: int  # steps after the first chunk with nothing planned
    idle_steps: int  # steps held before the first chunk arrived
    stale_dropped: int
    refusal: str | None = None
    closest_approach_m: float = float("inf")
    # Per executed step: (step, chunk index, row of that chunk); (step, -1, -1) for a hold.
    executed: list[tuple[int, int, int]] = field(default_factory=list)
    launches: list[int] = field(default_factory=list)  # the step each observation was taken at

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.SUCCESS


def run_latency_episode(
    scene: Scene,
    method: LatencyMethod,
    recorder: Recorder,
    instruction: str,
    settings: LatencySettings,
    *,
    horizon: int,
    keep_chunks: list[npt.NDArray[np.float32]] | None = None,
) -> LatencyEpisode:
    """Roll one episode of ``scene`` (mutated in place) under the settings' delay."""
    first_frame = recorder.renderer.render(scene.world, scene.third_person.camera(0)).rgb
    d, s = settings.delay_steps, settings.launch_every(horizon)
    refusal = method.begin(scene, first_frame, instruction)
    if refusal is not None:
        return LatencyEpisode(None, 0, 0, 0, d, s, 0, 0, 0, refusal)
    world = SimWorld(scene, recorder.kinematics, recorder.profile, rules=recorder.config.rules)
    queue = ChunkQueue(world.arm_position.astype(np.float32))
    mode = Mode.SYNC if settings.sync else Mode.RTC if settings.rtc else Mode.ASYNC
    config = SchedulerConfig(
        horizon, settings.execution_horizon, mode, rtc_method=settings.rtc_method
    )
    scheduler = ChunkScheduler(config)
    source: dict[int, tuple[int, int]] = {}  # planned step -> (chunk, row)
    # (arrives at step, request, chunk index, chunk): the scheduler keeps one in flight
    pending: tuple[int, Request, int, npt.NDArray[np.float32]] | None = None
    chunks = rtc_chunks = 0
    closest = float("inf")
    executed: list[tuple[int, int, int]] = []
    launches: list[int] = []

    def deliver(request: Request, index: int, chunk: npt.NDArray[np.float32]) -> None:
        if scheduler.arrived(request) is not Arrival.PUSH:
            return
        rows = scheduler.rows(chunk)
        stamp = scheduler.stamp(request, queue)
        result = queue.push(rows, stamp)
        scheduler.pushed(request, result, queue, stamp)
        if result.accepted:
            start = stamp + result.delay_steps
            for step in [k for k in source if k >= start]:
                del source[step]  # replace: the old plan from here on is gone
            for row in range(result.delay_steps, rows.shape[0]):
                source[stamp + row] = (index, row)

    while world.step_index < settings.max_steps:
        k = world.step_index
        if pending is not None and pending[0] <= k:
            deliver(*pending[1:])
            pending = None
        if scheduler.due(k, queue.buffered_steps):
            request = scheduler.capture(queue)
            images = recorder.observe(scene, k)
            state = world.arm_position.astype(np.float32)
            rtc = rtc_request(dict(request.fields))  # what a server would read from it
            if rtc is not None:
                actions = method.chunk_rtc(
                    images, state, rtc.leftover, rtc.delay_steps, rtc.execution_horizon,
                    rtc.method,
                )  # fmt: skip
                rtc_chunks += 1
            else:
                actions = method.chunk(images, state)
            if actions.shape != (horizon, 7) or not np.isfinite(actions).all():
                raise ValueError(f"method returned an invalid chunk of shape {actions.shape}")
            actions = np.ascontiguousarray(actions, dtype=np.float32)
            if keep_chunks is not None:
                keep_chunks.append(actions)
            chunks += 1
            launches.append(k)
            if d == 0:
                deliver(request, chunks - 1, actions)
            else:
                pending = (k + d, request, chunks - 1, actions)
        popped = queue.pop()
        executed_here = popped.status == "executed"
        chunk_row = source.pop(popped.step, (-1, -1)) if executed_here else (-1, -1)
        executed.append((popped.step, *chunk_row))
        done = world.step(popped.action).done
        closest = min(closest, _distance_to_target(scene, recorder, world))
        if done:
            break
    stats = queue.stats()
    outcome = world.outcome if world.outcome is not Outcome.RUNNING else Outcome.TIMEOUT
    return LatencyEpisode(
        outcome,
        world.step_index,
        chunks,
        rtc_chunks,
        d,
        s,
        stats.underruns,
        stats.idle_steps,
        stats.stale_steps_dropped,
        None,
        closest,
        executed,
        launches,
    )


def _distance_to_target(scene: Scene, recorder: Recorder, world: SimWorld) -> float:
    tcp = recorder.kinematics.tcp_pose(world.world.arm.q)[:3, 3]
    return float(np.linalg.norm(scene.target_bag.grasp_point - tcp))


# --- the sweep and its CLI --------------------------------------------------------------------


def sweep(
    method: LatencyMethod,
    recorder: Recorder,
    *,
    horizon: int,
    setting: str,
    delays_ms: list[float],
    modes: list[str],
    episodes: int,
    first_seed: int = 0,
    infer_ms: float = 25.0,
    execution_horizon: int = 8,
    max_steps: int = 400,
    viewpoint: str = "training",
    guided_infer_ms: float | None = None,
) -> dict[str, object]:
    """Every (mode, delay) cell on the same seeded scenes; a JSON-able report.
    ``guided_infer_ms`` is the ``guided`` cells' inference time (default ``infer_ms``)."""
    from cueflow_rt.eval.stats import wilson
    from cueflow_rt.grounding.templates import prompt_for
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise LatencyConfigError(f"modes are among {MODES}, got {modes}")
    if episodes < 1:
        raise LatencyConfigError("episodes must be at least 1")
    cells: list[dict[str, object]] = []
    # Check every cell's settings before the first episode runs.
    grid = [
        (mode, delay, settings_for(mode, delay, infer_ms, guided_infer_ms, execution_horizon,
                                    max_steps))
        for mode in modes for delay in delays_ms
    ]  # fmt: skip
    for _, _, cell_settings in grid:
        cell_settings.launch_every(horizon)
    cameras = CameraSetup.from_profiles()
    for mode, delay, cell_settings in grid:
        runs = []
        for i in range(episodes):
            scene = build_scene(Setting(setting), first_seed + i, Viewpoint(viewpoint), cameras)
            bag = scene.target_bag.spec
            value = str(bag.tag_value) if bag.tag_value is not None else bag.descriptor.value
            instruction = prompt_for(Setting(setting), value, i)
            runs.append(
                run_latency_episode(
                    scene, method, recorder, instruction, cell_settings, horizon=horizon
                )
            )
        rate = wilson(sum(r.success for r in runs), len(runs))
        cells.append(
            {
                "mode": mode,
                "round_trip_ms": delay,
                "infer_ms": cell_settings.infer_ms,
                "delay_steps": cell_settings.delay_steps,
                "launch_every": cell_settings.launch_every(horizon),
                "successes": rate.successes,
                "trials": rate.trials,
                "rate": rate.value,
                "wilson_low": rate.low,
                "wilson_high": rate.high,
                "outcomes": [r.outcome.value if r.outcome else "refused" for r in runs],
                "chunks": [r.chunks for r in runs],
                "rtc_chunks": [r.rtc_chunks for r in runs],
                "underruns": [r.underruns for r in runs],
                "stale_dropped": [r.stale_dropped for r in runs],
                "closest_approach_m": [r.closest_approach_m for r in runs],
            }
        )
    return {
        "setting": setting,
        "viewpoint": viewpoint,
        "episodes": episodes,
        "first_seed": first_seed,
        "infer_ms": infer_ms,
        "guided_infer_ms": guided_infer_ms if guided_infer_ms is not None else infer_ms,
        "execution_horizon": execution_horizon,
        "max_steps": max_steps,
        "horizon": horizon,
        "cells": cells,
    }


def settings_for(
    mode: str,
    round_trip_ms: float,
    infer_ms: float,
    guided_infer_ms: float | None,
    execution_horizon: int,
    max_steps: int,
) -> LatencySettings:
    """One cell's settings: the mode's real-time chunking and its inference time."""
    rtc, method = MODE_RTC[mode]
    infer = guided_infer_ms if mode == "guided" and guided_infer_ms is not None else infer_ms
    return LatencySettings(round_trip_ms, infer, rtc, execution_horizon, max_steps=max_steps,
                           rtc_method=method, sync=mode == "sync")  # fmt: skip


def markdown(report: dict[str, object]) -> str:
    cells = report["cells"]
    assert isinstance(cells, list)
    lines = [
        f"Delivery success vs injected round trip, setting {report['setting']}, "
        f"{report['episodes']} episodes per cell, inference {report['infer_ms']} ms assumed "
        f"({report.get('guided_infer_ms', report['infer_ms'])} ms for guided), "
        f"H = {report['horizon']}, {report.get('flow_steps', 'default')} flow steps, "
        f"noise scale {report.get('noise_scale', 1.0)}, "
        f"{report.get('chunk_samples', 1)} noise draw(s) per chunk.",
        "",
        "| mode | round trip ms | delay steps | launch every | success | Wilson 95 % "
        "| underruns / episode | stale dropped / episode |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cells:
        n = max(1, int(c["trials"]))
        lines.append(
            f"| {c['mode']} | {c['round_trip_ms']:g} | {c['delay_steps']} | {c['launch_every']} | "
            f"{c['successes']}/{c['trials']} ({100 * float(c['rate']):.0f} %) | "
            f"[{100 * float(c['wilson_low']):.0f}, {100 * float(c['wilson_high']):.0f}] | "
            f"{sum(c['underruns']) / n:.1f} | {sum(c['stale_dropped']) / n:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as error:
        raise argparse.ArgumentTypeError(
            f"expected numbers separated by commas: {text!r}"
        ) from error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="cueflow bench latency-success", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--base", type=Path, help="the base checkpoint (required)")
    parser.add_argument("--adapter", type=Path)
    parser.add_argument("--delays-ms", type=_floats, default=[0.0, 80.0, 300.0])
    parser.add_argument("--modes", default="rtc,naive", help=f"comma-separated, of {MODES}")
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--setting", default="I", choices=("I", "II", "III"))
    parser.add_argument("--viewpoint", default="training")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--infer-ms", type=float, default=25.0)
    parser.add_argument(
        "--guided-infer-ms", type=float, help="the guided cells' (default: --infer-ms)"
    )
    parser.add_argument("--execution-horizon", type=int, help="default: the base's")
    parser.add_argument(
        "--flow-steps", type=int, help="Euler steps per chunk (default: the base's)"
    )
    parser.add_argument(
        "--noise-scale",
        type=noise_scale_arg,
        default=1.0,
        help="std of the noise a chunk starts from (1: the training prior; 0.5: colder)",
    )
    add_chunk_samples_argument(parser)
    add_noise_seed_argument(parser)
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--out", type=Path, default=Path("runs/latency_success"))
    args = parser.parse_args(argv)
    if args.base is None:  # not argparse's required: `cueflow bench all` goes on without it
        print(
            "latency-success needs --base CKPT (a trained base; --adapter for Ours)",
            file=sys.stderr,
        )
        return 2

    import torch

    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.config import load_arm_profile
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.set_num_threads(1)
    predictor = ChunkPredictor.from_checkpoints(
        args.base,
        args.adapter,
        num_steps=args.flow_steps,
        noise_scale=args.noise_scale,
        samples=args.chunk_samples,
    )
    c = predictor.base.config
    method = PredictorMethod(predictor, OfflineBackend() if args.adapter else None, args.noise_seed)
    recorder = Recorder(
        PiperKinematics.from_profile("piper"),
        load_arm_profile("piper"),
        record_config_for(c),  # the views the base was trained on
    )
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    try:
        method.check_modes(modes)
        report = sweep(
            method,
            recorder,
            horizon=c.horizon,
            setting=args.setting,
            delays_ms=args.delays_ms,
            modes=modes,
            episodes=args.episodes,
            first_seed=args.first_seed,
            infer_ms=args.infer_ms,
            execution_horizon=args.execution_horizon or c.execution_horizon,
            max_steps=args.max_steps,
            viewpoint=args.viewpoint,
            guided_infer_ms=args.guided_infer_ms,
        )
    except LatencyConfigError as error:
        parser.error(str(error))
    report["base"], report["adapter"] = str(args.base), str(args.adapter) if args.adapter else None
    report["flow_steps"] = predictor.num_steps
    report["noise_scale"] = predictor.noise_scale
    report["chunk_samples"] = predictor.samples
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(report, indent=2) + "\n")
    table = markdown(report)
    (args.out / "table.md").write_text(table)
    print(table)
    print(f"written to {args.out}/ (results.json, table.md)")
    return 0


__all__ = [
    "LatencyConfigError",
    "LatencyEpisode",
    "LatencySettings",
    "PredictorMethod",
    "main",
    "run_latency_episode",
    "settings_for",
    "sweep",
]

if __name__ == "__main__":
    raise SystemExit(main())
