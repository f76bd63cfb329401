"""One run: the server and the arm up, every configuration in turn, the component timings.

The main thread runs the bridge's 200 Hz tick (under SCHED_FIFO where permitted) and recovers the
arm from an e-stop where it can; a controller thread grounds the task once, warms up, and runs
each configuration's producer (:class:`~cueflow_rt.bench.e2e.producer.InferenceLoop`) for its
share of action periods.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cueflow_rt.bench.e2e.components import policy_components
from cueflow_rt.bench.e2e.measure import Segment, queue_counts, summarize
from cueflow_rt.bench.e2e.options import PERIOD_S, SCHEDULER_MODES, BenchConfigError, Options
from cueflow_rt.bench.e2e.probes import ArmProbes
from cueflow_rt.bench.e2e.processes import (
    Arm,
    cpu_split,
    open_arm,
    producer_scheduling,
    start_server,
    stop_server,
)
from cueflow_rt.bench.e2e.producer import InferenceLoop
from cueflow_rt.bench.e2e.results import E2EResult, Machine, RawSeries, RunInfo
from cueflow_rt.bench.e2e.scene import policy_view, scene_first_frame


@dataclass
class _InfoSoFar:
    """:class:`RunInfo` as the run fills it in (the tick's thread and the controller's)."""

    scheduling: str | None = None
    producer_scheduling: str | None = None
    first_request_ms: float | None = None
    grounding: dict[str, object] | None = None
    horizon: int | None = None
    execution_horizon: int | None = None
    rtc_mode: str | None = None
    flow_steps: int | None = None
    compiled_expert: bool | None = None
    cpus: str | None = None
    estops: list[str] = field(default_factory=list)
    aborted: str | None = None

    def frozen(self) -> RunInfo:
        return RunInfo(**{**asdict(self), "estops": tuple(self.estops)})


@dataclass
class _Run:
    """What the tick (main thread) and the controller thread share during a run."""

    options: Options
    port: int
    bridge: Any
    frame: np.ndarray
    instruction: str
    probes: ArmProbes = field(default_factory=ArmProbes)
    segments: list[Segment] = field(default_factory=list)
    info: _InfoSoFar = field(default_factory=_InfoSoFar)
    errors: list[BaseException] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)  # the arm is lost: stop

    def controller(self) -> None:
        from cueflow_rt.runtime.client import PolicyClient

        try:
            # The producer side (this thread, the inference threads and the websocket's reader,
            # which inherit it): real-time below the tick, or the default. Under SCHED_OTHER on a
            # loaded machine a producer thread can be descheduled while it holds the GIL, and the
            # FIFO tick then waits for it (priority inversion).
            self.info.producer_scheduling = producer_scheduling(self.options.sched)
            client = PolicyClient(f"ws://127.0.0.1:{self.port}")
            try:
                self._configurations(client)
            finally:
                client.close()
        except BaseException as error:
            self.errors.append(error)
        finally:
            self.done.set()

    def _configurations(self, client: Any) -> None:
        images = client.observation_spec.arrays["observation/images"].shape
        horizon = int(client.action_spec.horizon)
        declared = client.action_spec.execution_horizon
        s = self.options.execution_horizon or declared or max(1, horizon // 2)
        view = policy_view(self.frame, int(images[1]))
        obs = {
            "observation/images": np.stack([view] * int(images[0])).astype(np.uint8),
            "observation/state": np.zeros(7, np.float32),
            "prompt": self.instruction,
            "task/id": "bench",
        }
        self._ground(client, obs)
        self.info.horizon, self.info.execution_horizon = horizon, s
        self.info.rtc_mode = str(client.action_spec.extras.get("rtc_mode", "guided"))
        steps = client.action_spec.extras.get("flow_steps")
        self.info.flow_steps = None if steps is None else int(steps)
        compiled = client.action_spec.extras.get("compiled_expert")
        self.info.compiled_expert = None if compiled is None else bool(compiled)
        check_modes(self.options.modes, client.action_spec.extras)

        def infer(o: dict[str, Any]) -> dict[str, Any]:
            reply: dict[str, Any] = client.infer(o, timeout_s=30)
            return reply

        def loop(seg: Segment, mode: str, rtt_ms: float) -> InferenceLoop:
            return InferenceLoop(infer, self.bridge, obs, mode=mode, rtt_s=rtt_ms / 1e3,
                                 horizon=horizon, execution_horizon=s, segment=seg)  # fmt: skip

        warm = Segment(0.0, "warmup")
        self._produce(
            loop(warm, "rtc", 0.0), lambda: len(warm.chunks) >= self.options.warmup_chunks
        )
        seconds = self.options.cycles * PERIOD_S
        for rtt_ms in self.options.rtt_ms:
            for mode in self.options.modes:
                if self.abort.is_set():
                    return
                seg = Segment(rtt_ms, mode)
                before = self.bridge.queue.stats()
                self.probes.segment = seg
                start = time.perf_counter()
                self._produce(loop(seg, mode, rtt_ms), _past(start + seconds))
                self.probes.segment = None
                seg.end_step = int(self.bridge.queue.next_step)
                seg.seconds = time.perf_counter() - start
                seg.queue = queue_counts(before, self.bridge.queue.stats())
                self.segments.append(seg)
                print(f"  {mode:5s} rtt {rtt_ms:4.0f} ms: {len(seg.chunks)} chunks, "
                      f"{seg.queue['underruns']} underruns", flush=True)  # fmt: skip

    def _ground(self, client: Any, obs: dict[str, Any]) -> None:
        """The task's first request: System 2 grounds the instruction once."""
        t0 = time.perf_counter()
        first = client.infer({**obs, "task/first_frame": self.frame}, timeout_s=60)
        self.info.first_request_ms = (time.perf_counter() - t0) * 1e3
        self.info.grounding = dict(first.get("grounding", {}))
        if self.info.grounding.get("status") != "ready":
            raise RuntimeError(f"the benchmark's task did not ground: {self.info.grounding}")

    def _produce(self, loop: InferenceLoop, finished: Callable[[], bool]) -> None:
        """One producer thread until ``finished()`` (or the arm is lost, or the loop ends)."""
        thread = threading.Thread(target=loop.run, daemon=True)
        thread.start()
        while not self.abort.is_set() and thread.is_alive() and not finished():
            time.sleep(0.01)
        loop.stop.set()
        thread.join(30)

    def on_tick(self, result: Any) -> None:
        seg = self.probes.segment
        if seg is not None:
            if result.motion.value == "holding":
                seg.hold_ticks += 1
            for fault in result.new_faults:
                seg.faults[fault.value] += 1

    def tick_until_done(self) -> None:
        """The 200 Hz tick on this thread; an e-stop is a result: noted, recovered at rest."""
        from cueflow_rt.arm.errors import BridgeError

        bridge = self.bridge
        while not self.done.is_set():
            try:
                bridge.run(None, on_tick=self.on_tick, until=self.done.is_set, handle_signals=False)
            except BridgeError as error:
                text = f"{type(error).__name__}: {bridge.stop_fault}"
                if self.probes.segment is not None:
                    self.probes.segment.estops.append(text)
                self.info.estops.append(text)
                time.sleep(0.2)
                try:
                    bridge.recover()
                    bridge.activate()
                except BridgeError as failed:  # not at rest, or the arm will not come back
                    self.info.aborted = f"no recovery after {text}: {failed}"
                    self.abort.set()
                    return
                self.probes.attach_smoother(bridge)


def check_modes(modes: tuple[str, ...], extras: dict[str, Any]) -> None:
    """BenchConfigError for a mode naming a method the server does not declare."""
    offered = extras.get("rtc_modes", [extras.get("rtc_mode", "guided")])
    for mode in modes:
        method = SCHEDULER_MODES[mode][1]
        if method is not None and method not in offered:
            raise BenchConfigError(
                f"mode {mode}: the server offers real-time chunking {offered} only (a base "
                "trained with committed prefixes offers 'trained')"
            )


def _past(deadline: float) -> Callable[[], bool]:
    return lambda: time.perf_counter() >= deadline


def _drive(state: _Run) -> None:
    from cueflow_rt.arm.realtime import use_fifo_scheduling
    from cueflow_rt.bench.tick import _default_scheduling

    # Threads first (they inherit this thread's policy at creation; the controller resets).
    thread = threading.Thread(target=state.controller, name="bench-controller", daemon=True)
    fifo = state.options.sched == "fifo"
    state.info.scheduling = use_fifo_scheduling() if fifo else "SCHED_OTHER (asked for)"
    state.probes.attach(state.bridge)
    thread.start()
    state.tick_until_done()
    thread.join(60)
    if fifo:
        _default_scheduling()
    if state.errors:
        raise state.errors[0]


def run(options: Options) -> E2EResult:
    """Run every configuration and the component timings."""
    options.check()
    load_before = os.getloadavg()
    seconds = options.cycles * PERIOD_S
    total = len(options.rtt_ms) * len(options.modes) * (seconds + 5.0) + 120.0
    split = cpu_split() if options.cpus == "split" else None
    own_cpus = os.sched_getaffinity(0) if split is not None else None
    server, port = start_server(options, None if split is None else split[0])
    if split is not None:
        # This process and what it starts from here on (the emulated arm): the other CPUs.
        os.sched_setaffinity(0, split[1])
    arm: Arm | None = None
    # Rendered before the arm is active: the renderer's numpy calls keep the GIL for up to
    # 55 ms, which would stall the tick (it is set-up, not a part of the loop).
    frame, instruction = scene_first_frame()
    state: _Run | None = None
    try:
        arm = open_arm(options, total)
        arm.bridge.configure()
        arm.bridge.activate()
        state = _Run(options, port, arm.bridge, frame, instruction)
        state.info.cpus = _cpus_note(split)
        _drive(state)
    finally:
        if state is not None:
            state.probes.detach()
        if arm is not None:
            arm.close()
        stop_server(server)
        if own_cpus is not None:
            os.sched_setaffinity(0, own_cpus)  # the caller's CPUs again
    return _results(options, state, load_before, policy_components(options))


def _cpus_note(split: tuple[set[int], set[int]] | None) -> str:
    if split is None:
        return "shared"
    return f"split: server on {sorted(split[0])}, robot side on {sorted(split[1])}"


def _results(options: Options, state: _Run, load_before: tuple[float, ...],
             policy_side: dict[str, dict[str, float]]) -> E2EResult:  # fmt: skip
    segments = state.segments
    return E2EResult(
        options={k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()},
        machine=Machine(os.cpu_count(), load_before),
        period_ms=PERIOD_S * 1e3,
        info=state.info.frozen(),
        configs=tuple(summarize(s, options.cycles) for s in segments),
        components_us={**policy_side, **state.probes.summary()},
        raw=RawSeries(
            latency_ms={
                f"{s.mode}@{s.rtt_ms:g}": [c.latency_s * 1e3 for c in s.chunks] for s in segments
            },
            jitter_us={
                f"{s.mode}@{s.rtt_ms:g}": (
                    np.abs(np.diff(s.tick_start.values) - 0.005) * 1e6
                ).tolist()
                for s in segments
            },
        ),
    )
