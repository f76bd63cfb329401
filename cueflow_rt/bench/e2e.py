"""Benchmark: the whole loop, observation -> chunk -> 200 Hz tick -> CAN, at the 15 Hz action rate.

``cueflow bench e2e [--cycles 1000] [--rtt-ms 0 40 80] [--modes rtc async sync] --out DIR``

Three processes, as on a robot with an off-board workstation:

* the **policy server** (``cueflow_rt.bench.e2e_server``; the steered built-in policy with
  real-time chunking, torch on one thread) on loopback;
* the **emulated PiPER** (its own process on udp_multicast inside a private network namespace, as
  ``cueflow bench tick`` does; ``--bus virtual`` puts it in this process on python-can's virtual
  bus instead);
* this process as the **robot bridge**: the 200 Hz tick (queue.sample -> limits -> Ruckig ->
  codec -> bus send; SCHED_FIFO where permitted) on the main thread, and an asynchronous
  inference thread that stamps each observation with the queue's ``next_step`` when it is
  captured, sends it over the websocket with an injected network round trip (half before the
  send, half after the reply), and pushes the chunk into the bridge's ChunkQueue with that stamp.

Per injected round trip and client mode (``--cycles`` action periods each, 66.7 ms apart):

* ``rtc``: real-time chunking. Observations at 15 Hz (back to back when a chunk takes longer);
  each carries the queue's leftover plan, the delay ``d`` (the max of the last 16 measured
  delays, in consumed steps) and ``s = max(1, d)``; the server inpaints the chunk onto it. When
  nothing is planned (the first chunk, or after the plan ran out) the request is a plain one.
* ``async``: the same loop without the leftover: each chunk replaces the plan, its stale first
  steps dropped by the queue (naive asynchronous chunking).
* ``sync``: synchronous chunking (openpi's ActionChunkBroker, ``cueflow eval``): the first
  ``--execution-horizon`` steps of a chunk are executed, then the next observation is taken.
  The clock does not stop while it is computed: what arrives late is an underrun.

Reported: obs -> chunk latency p50/p99/max (capture to push, the injected round trip included),
the server's own inference time, deadline misses (a chunk later than one action period), queue
underruns (steps that passed with nothing planned, after the first chunk), the 200 Hz tick's
period jitter and work, and a breakdown by component. The arm-side components (queue, limits,
Ruckig, codec, bus send) are timed inside the live ticks of this run; the policy-side ones
(System 2 grounding, prefix encoding, sampling unsteered / steered / steered with RTC, the Rust
integrator alone) on the same models in this process after the loop, one torch thread.

Targets (DESIGN.md §6; reported, not asserted): obs -> chunk p99 < 66 ms and no deadline miss
at 0 ms; no underrun at 40 and 80 ms with RTC; tick jitter p99 < 1 ms.

With ``--base``/``--adapter`` it serves those checkpoints; otherwise randomly initialized models
of the default size (timing does not depend on the weights) whose actions stay near the rest pose.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import QueueStats

PERIOD_S = 1.0 / 15.0
MODES = ("rtc", "async", "sync")
_NETNS_ENV = "CUEFLOW_BENCH_E2E_NETNS"


class BenchConfigError(ValueError):
    """Options the benchmark cannot run with."""


@dataclass(frozen=True)
class Options:
    cycles: int = 1000
    rtt_ms: tuple[float, ...] = (0.0, 40.0, 80.0)
    modes: tuple[str, ...] = MODES
    execution_horizon: int | None = None  # sync mode; None: H / 2
    base: Path | None = None
    adapter: Path | None = None
    tiny: bool = False  # a tiny untrained model (tests)
    bus: str = "udp_multicast"  # or "virtual"
    sched: str = "fifo"  # or "other"
    component_reps: int = 50
    component_budget_s: float = 180.0  # the policy-side timings stop after this (>= 1 round)
    warmup_chunks: int = 10

    def check(self) -> None:
        if self.cycles < 1:
            raise BenchConfigError("--cycles must be at least 1")
        if not self.rtt_ms or any(not (math.isfinite(r) and 0 <= r <= 2000) for r in self.rtt_ms):
            raise BenchConfigError("round trips must be finite, in 0..2000 ms")
        bad = [m for m in self.modes if m not in MODES]
        if not self.modes or bad:
            raise BenchConfigError(f"modes must be among {MODES}, got {list(self.modes)}")
        if self.execution_horizon is not None and self.execution_horizon < 1:
            raise BenchConfigError("--execution-horizon must be at least 1")
        if self.bus not in ("udp_multicast", "virtual"):
            raise BenchConfigError("--bus is udp_multicast or virtual")
        if self.sched not in ("fifo", "other"):
            raise BenchConfigError("--sched is fifo or other")
        if self.component_reps < 1:
            raise BenchConfigError("--component-reps must be at least 1")
        if not self.component_budget_s > 0:
            raise BenchConfigError("--component-budget-s must be > 0")
        if self.adapter is not None and self.base is None:
            raise BenchConfigError("--adapter needs --base")


# --- measurements ---------------------------------------------------------------------------


class Series:
    """Durations (s) into a preallocated buffer: no allocation in the tick."""

    def __init__(self, capacity: int = 1 << 18) -> None:
        self._a: npt.NDArray[np.float64] = np.zeros(capacity)
        self.n = 0
        self.dropped = 0

    def add(self, x: float) -> None:
        if self.n < self._a.shape[0]:
            self._a[self.n] = x
            self.n += 1
        else:
            self.dropped += 1

    @property
    def values(self) -> npt.NDArray[np.float64]:
        return self._a[: self.n]


def percentiles(values: npt.ArrayLike, scale: float = 1.0) -> dict[str, float]:
    """p50/p99/max (and the count) of ``values * scale``; NaN where there is nothing."""
    a = np.asarray(values, dtype=np.float64) * scale
    if a.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def queue_counts(before: QueueStats, after: QueueStats) -> dict[str, int]:
    """What a stretch of the run did to the queue: the difference of two cumulative stats."""
    names = (
        "steps_consumed",
        "steps_executed",
        "underruns",
        "idle_steps",
        "stale_steps_dropped",
        "chunks_accepted",
        "chunks_rejected",
    )
    return {n: int(getattr(after, n)) - int(getattr(before, n)) for n in names}


def underrun_gaps(statuses: Sequence[str]) -> dict[str, int]:
    """Underruns and the longest run of them in a sequence of per-step pop statuses."""
    longest = run = count = 0
    for status in statuses:
        if status == "underrun":
            count, run = count + 1, run + 1
            longest = max(longest, run)
        else:
            run = 0
    return {"underruns": count, "max_gap": longest}


@dataclass
class ChunkRecord:
    k_obs: int
    latency_s: float
    server_infer_ms: float
    delay_steps: int  # consumed steps between capture and push (the queue's count)
    status: str
    rtc: bool  # the server took the RTC path
    rtc_delay: int  # d the client asked for (RTC only, else -1)


@dataclass
class Segment:
    """One configuration's figures as they are collected."""

    rtt_ms: float
    mode: str
    chunks: list[ChunkRecord] = field(default_factory=list)
    tick_start: Series = field(default_factory=lambda: Series(1 << 16))
    tick_work: Series = field(default_factory=lambda: Series(1 << 16))
    hold_ticks: int = 0
    queue: dict[str, int] = field(default_factory=dict)
    faults: collections.Counter[str] = field(default_factory=collections.Counter)
    estops: list[str] = field(default_factory=list)
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)  # what ended the producer early


def summarize(seg: Segment, cycles: int) -> dict[str, Any]:
    lat = np.array([c.latency_s for c in seg.chunks])
    starts = seg.tick_start.values
    jitter = np.abs(np.diff(starts) - 0.005) if starts.size > 1 else np.zeros(0)
    accepted = [c for c in seg.chunks if c.status == "accepted"]
    return {
        "rtt_ms": seg.rtt_ms,
        "mode": seg.mode,
        "cycles": cycles,
        "seconds": seg.seconds,
        "chunks": len(seg.chunks),
        "chunks_rtc": sum(c.rtc for c in seg.chunks),
        "latency_ms": percentiles(lat, 1e3),
        "server_infer_ms": percentiles([c.server_infer_ms for c in seg.chunks]),
        "deadline_misses": int((lat > PERIOD_S).sum()),
        "chunks_accepted": len(accepted),
        # Every chunk's delay, rejected (expired) ones included: their latency is real.
        "delay_steps": percentiles([c.delay_steps for c in seg.chunks]),
        "rtc_delay_asked": percentiles([c.rtc_delay for c in seg.chunks if c.rtc_delay >= 0]),
        "queue": seg.queue,
        "underruns": seg.queue.get("underruns", 0),
        "hold_ticks": seg.hold_ticks,
        "faults": dict(seg.faults),
        "estops": seg.estops,
        "producer_errors": seg.errors,
        "tick_jitter_us": percentiles(jitter, 1e6),
        "tick_work_us": percentiles(seg.tick_work.values, 1e6),
    }


# --- the arm side: instrumentation of the live tick -------------------------------------------


class _TimedQueue:
    """The bridge's ChunkQueue with ``sample`` and ``push`` timed; everything else forwarded."""

    def __init__(self, queue: Any, sample: Series, push: Series) -> None:
        self._queue, self._sample, self._push = queue, sample, push

    def sample(self, t: float) -> Any:
        t0 = time.perf_counter()
        out = self._queue.sample(t)
        self._sample.add(time.perf_counter() - t0)
        return out

    def push(self, chunk: Any, k_obs: int) -> Any:
        t0 = time.perf_counter()
        out = self._queue.push(chunk, k_obs)
        self._push.add(time.perf_counter() - t0)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._queue, name)


def _timed(fn: Callable[..., Any], series: Series) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        series.add(time.perf_counter() - t0)
        return out

    return wrapper


class ArmProbes:
    """Times the tick's pieces in place (instance attributes shadow the bridge's methods)."""

    def __init__(self) -> None:
        names = ("queue_sample", "queue_push", "limits", "ruckig", "codec", "bus_send_tick")
        self.series = {n: Series() for n in names}
        self._send_acc = 0.0
        self._restore: list[Callable[[], None]] = []
        self.segment: Segment | None = None

    def attach(self, bridge: Any) -> None:
        import cueflow_rt.arm.bridge as bridge_module

        s = self.series
        if not isinstance(bridge.queue, _TimedQueue):
            bridge.queue = _TimedQueue(bridge.queue, s["queue_sample"], s["queue_push"])
        bridge._checked_target = _timed(bridge._checked_target, s["limits"])
        self.attach_smoother(bridge)
        original_encode = getattr(bridge_module, "encode_joint_command_into")  # noqa: B009
        setattr(bridge_module, "encode_joint_command_into", _timed(original_encode, s["codec"]))  # noqa: B010
        self._restore.append(
            lambda: setattr(bridge_module, "encode_joint_command_into", original_encode)
        )
        bus = bridge.link.bus
        original_send = bus.send

        def send(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            out = original_send(*args, **kwargs)
            self._send_acc += time.perf_counter() - t0
            return out

        bus.send = send
        self._restore.append(lambda: setattr(bus, "send", original_send))
        timer = bridge.timer
        original_record = timer.record

        def record(start: float, work: float) -> None:
            original_record(start, work)
            if self._send_acc > 0.0:
                s["bus_send_tick"].add(self._send_acc)
                self._send_acc = 0.0
            seg = self.segment
            if seg is not None:
                seg.tick_start.add(start)
                seg.tick_work.add(work)

        timer.record = record
        self._restore.append(lambda: setattr(timer, "record", original_record))

    def attach_smoother(self, bridge: Any) -> None:
        """After every ``activate`` (it builds a new smoother)."""
        smoother = bridge.smoother
        if smoother is not None and not getattr(smoother, "_bench_timed", False):
            smoother.update = _timed(smoother.update, self.series["ruckig"])
            smoother._bench_timed = True

    def detach(self) -> None:
        for undo in reversed(self._restore):
            undo()
        self._restore.clear()

    def summary(self) -> dict[str, dict[str, float]]:
        return {n: percentiles(s.values, 1e6) for n, s in self.series.items()}


# --- processes --------------------------------------------------------------------------------


def _start_server(options: Options) -> tuple[subprocess.Popen[str], int]:
    from cueflow_rt.bench.tick import _default_scheduling

    cmd = [sys.executable, "-m", "cueflow_rt.bench.e2e_server"]
    if options.base is not None:
        cmd += ["--base", str(options.base)]
    if options.adapter is not None:
        cmd += ["--adapter", str(options.adapter)]
    if options.tiny:
        cmd.append("--tiny")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        preexec_fn=_default_scheduling,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    try:
        port = int(json.loads(line)["port"])
    except (ValueError, KeyError, TypeError) as error:
        proc.kill()
        raise RuntimeError(f"the policy server did not start: {line!r}") from error
    return proc, port


PRODUCER_PRIORITY = 30  # below the tick (50) and the emulated arm's controller (40)


def _producer_scheduling(sched: str) -> str:
    """The calling thread under SCHED_FIFO ``PRODUCER_PRIORITY`` (``sched="fifo"``) or back to
    SCHED_OTHER; what happened."""
    from cueflow_rt.arm.realtime import use_fifo_scheduling
    from cueflow_rt.bench.tick import _default_scheduling

    if sched == "fifo":
        return use_fifo_scheduling(PRODUCER_PRIORITY)
    _default_scheduling()
    return "SCHED_OTHER"


def _stop_server(proc: subprocess.Popen[str]) -> None:
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def _reexec_in_private_netns(argv: list[str]) -> int | None:
    """This benchmark again inside ``unshare -n`` with lo up and a multicast route (the
    emulator's udp_multicast bus must not leave the machine). None where that is impossible."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    quoted = ["'" + a.replace("'", "'\\''") + "'" for a in argv]
    inner = " ".join([sys.executable, "-m", "cueflow_rt.bench.e2e", *quoted])
    script = f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"
    env = dict(os.environ, **{_NETNS_ENV: "1"})
    for flags in (["-n"], ["-rn"]):
        if subprocess.run(["unshare", *flags, "true"], capture_output=True).returncode == 0:
            return subprocess.call(["unshare", *flags, "sh", "-c", script], env=env)
    return None


@dataclass
class _Arm:
    bridge: Any
    close: Callable[[], None]


def _open_arm(options: Options, seconds: float) -> _Arm:
    import can

    from cueflow_rt.arm.bridge import ArmBridge
    from cueflow_rt.config import load_arm_profile

    profile = load_arm_profile("piper_emulated")
    setup_s = 60.0  # configure and enable: set-up, not measured
    if options.bus == "virtual":
        # The emulator's thread shares this process's GIL (and, in tests, a starved CPU): a
        # feedback timeout with a wide margin; udp_multicast keeps the profile's 50 ms.
        safety = dataclasses.replace(profile.safety, feedback_stale_timeout_s=1.0)
        profile = dataclasses.replace(profile, safety=safety)
        from cueflow_rt.arm.emulator import PiperEmulator

        channel = f"bench_e2e_{os.getpid()}"
        emulator = PiperEmulator(can.Bus(interface="virtual", channel=channel), profile)
        emulator.start()
        bridge = ArmBridge(
            profile,
            can.Bus(interface="virtual", channel=channel),
            configure_timeout_s=setup_s,
            enable_timeout_s=setup_s,
        )

        def close_virtual() -> None:
            bridge.close()
            emulator.stop()
            emulator.bus.shutdown()

        return _Arm(bridge, close_virtual)
    from cueflow_rt.arm.can_bus import DEFAULT_MULTICAST_GROUP, open_bus
    from cueflow_rt.bench.tick import _start_emulator

    proc = _start_emulator(
        "udp_multicast", DEFAULT_MULTICAST_GROUP, seconds, options.sched == "fifo"
    )
    bridge = ArmBridge(
        profile,
        open_bus("udp_multicast", DEFAULT_MULTICAST_GROUP),
        configure_timeout_s=setup_s,
        enable_timeout_s=setup_s,
    )

    def close_udp() -> None:
        import signal

        bridge.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()

    return _Arm(bridge, close_udp)


# --- the robot side's inference loop ----------------------------------------------------------


def _scene_first_frame() -> tuple[np.ndarray, str]:
    """The full-resolution first frame of a scene and an instruction for it."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.sim.render import Renderer
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    # Setting I (a colour word): the simplest grounding, so the benchmark does not depend on
    # tag reading; what System 2 costs is timed as a component either way.
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0)
    )
    return frame.rgb, f"give me the {scene.target_bag.spec.descriptor.value} bag"


def _policy_view(rgb: np.ndarray, image_size: int) -> np.ndarray:
    """The policy's view of a full-resolution frame."""
    from cueflow_rt.policy.config import BaseConfig

    transform = BaseConfig(image_size=image_size).image_transform(rgb.shape[1], rgb.shape[0])
    return transform.apply(rgb)


class InferenceLoop:
    """The bridge's producer thread for one configuration (see the module doc for the modes)."""

    def __init__(
        self,
        infer: Callable[[dict[str, Any]], dict[str, Any]],
        bridge: Any,
        obs: dict[str, Any],
        *,
        mode: str,
        rtt_s: float,
        horizon: int,
        execution_horizon: int,
        segment: Segment,
    ) -> None:
        self.infer, self.bridge, self.obs = infer, bridge, obs
        self.mode, self.rtt_s = mode, rtt_s
        self.horizon, self.execution_horizon = horizon, execution_horizon
        self.segment = segment
        self.delays: collections.deque[int] = collections.deque(maxlen=16)  # as the queue's
        self.stop = threading.Event()

    def _wait_until(self, deadline: float) -> None:
        while not self.stop.is_set():
            left = deadline - time.perf_counter()
            if left <= 0:
                return
            self.stop.wait(min(left, 0.05))

    def _wait_for_empty_plan(self) -> None:
        while not self.stop.is_set() and self.bridge.queue.buffered_steps > 0:
            time.sleep(0.001)

    def run(self) -> None:
        next_capture = time.perf_counter()
        queue = self.bridge.queue
        while not self.stop.is_set():
            if self.mode == "sync":
                self._wait_for_empty_plan()
            else:
                self._wait_until(next_capture)
            if self.stop.is_set():
                return
            t0 = time.perf_counter()
            plan = queue.leftover()
            k_obs = int(plan.start_step)
            obs = {**self.obs, "observation/state": np.asarray(queue.hold_target, np.float32)}
            rtc_delay = -1
            if self.mode == "rtc" and plan.real_steps > 0:  # nothing planned: nothing to inpaint
                rtc_delay = min(max(self.delays, default=0), self.horizon // 2)
                obs["rtc/leftover"] = np.ascontiguousarray(plan.actions, dtype=np.float32)
                obs["rtc/delay_steps"] = rtc_delay
                obs["rtc/execution_horizon"] = max(1, rtc_delay)
            time.sleep(self.rtt_s / 2)
            try:
                reply = self.infer(obs)
            except Exception as error:  # the link or the server: a result, and the loop's end
                self.segment.errors.append(f"{type(error).__name__}: {error}")
                return
            time.sleep(self.rtt_s / 2)
            chunk = np.asarray(reply["actions"], dtype=np.float32)
            if self.mode == "sync":
                chunk = chunk[: self.execution_horizon]
            result = self.bridge.push_chunk(chunk, k_obs)
            t1 = time.perf_counter()
            self.delays.append(int(result.delay_steps))
            self.segment.chunks.append(
                ChunkRecord(
                    k_obs,
                    t1 - t0,
                    float(reply.get("server_timing", {}).get("infer_ms", math.nan)),
                    int(result.delay_steps),
                    str(result.status),
                    bool(reply.get("rtc", False)),
                    rtc_delay,
                )
            )
            next_capture = max(t0 + PERIOD_S, t1)  # 15 Hz, or back to back when slower


# --- the run ----------------------------------------------------------------------------------


def run(options: Options) -> dict[str, Any]:
    """Run every configuration and the component timings; the results as a JSON-able dict."""
    from cueflow_rt.arm.errors import BridgeError
    from cueflow_rt.arm.realtime import use_fifo_scheduling
    from cueflow_rt.bench.tick import _default_scheduling
    from cueflow_rt.runtime.client import PolicyClient

    options.check()
    load_before = list(os.getloadavg())
    configs = [(r, m) for r in options.rtt_ms for m in options.modes]
    seconds = options.cycles * PERIOD_S
    total = len(configs) * (seconds + 5.0) + 120.0
    server, port = _start_server(options)
    arm: _Arm | None = None
    probes = ArmProbes()
    segments: list[Segment] = []
    done = threading.Event()
    abort = threading.Event()  # the arm could not be recovered: end the run
    errors: list[BaseException] = []
    info: dict[str, Any] = {}
    # Rendered before the arm is active: the renderer's numpy calls keep the GIL for up to
    # 55 ms, which would stall the tick (it is set-up, not a part of the loop).
    frame, instruction = _scene_first_frame()
    try:
        arm = _open_arm(options, total)
        bridge = arm.bridge
        bridge.configure()
        bridge.activate()
        sched = "SCHED_OTHER (asked for)"

        def controller() -> None:
            try:
                # The producer side (this thread, the inference threads and the websocket's
                # reader, which inherit it): real-time below the tick, or the default. Under
                # SCHED_OTHER on a loaded machine a producer thread can be descheduled while it
                # holds the GIL, and the FIFO tick then waits for it (priority inversion).
                info["producer_scheduling"] = _producer_scheduling(options.sched)
                client = PolicyClient(f"ws://127.0.0.1:{port}")
                images_spec = client.observation_spec.arrays["observation/images"].shape
                horizon = int(client.action_spec.horizon)
                s_sync = options.execution_horizon or max(1, horizon // 2)
                view = _policy_view(frame, int(images_spec[1]))
                obs = {
                    "observation/images": np.stack([view] * int(images_spec[0])).astype(np.uint8),
                    "observation/state": np.zeros(7, np.float32),
                    "prompt": instruction,
                    "task/id": "bench",
                }
                t0 = time.perf_counter()
                first = client.infer({**obs, "task/first_frame": frame}, timeout_s=60)
                info["first_request_ms"] = (time.perf_counter() - t0) * 1e3
                info["grounding"] = first.get("grounding", {})
                if info["grounding"].get("status") != "ready":
                    raise RuntimeError(f"the benchmark's task did not ground: {info['grounding']}")
                info["horizon"], info["execution_horizon_sync"] = horizon, s_sync
                warm = Segment(0.0, "warmup")
                loop = InferenceLoop(
                    lambda o: client.infer(o, timeout_s=30), bridge, obs, mode="rtc",
                    rtt_s=0.0, horizon=horizon, execution_horizon=s_sync, segment=warm,
                )  # fmt: skip
                thread = threading.Thread(target=loop.run, daemon=True)
                thread.start()
                while len(warm.chunks) < options.warmup_chunks and thread.is_alive():
                    time.sleep(0.01)
                loop.stop.set()
                thread.join(30)
                for rtt_ms, mode in configs:
                    seg = Segment(rtt_ms, mode)
                    before = bridge.queue.stats()
                    probes.segment = seg
                    loop = InferenceLoop(
                        lambda o: client.infer(o, timeout_s=30), bridge, obs, mode=mode,
                        rtt_s=rtt_ms / 1e3, horizon=horizon, execution_horizon=s_sync, segment=seg,
                    )  # fmt: skip
                    if abort.is_set():
                        break
                    thread = threading.Thread(target=loop.run, daemon=True)
                    start = time.perf_counter()
                    thread.start()
                    while not abort.is_set() and time.perf_counter() < start + seconds:
                        time.sleep(min(0.05, max(0.0, start + seconds - time.perf_counter())))
                    loop.stop.set()
                    thread.join(30)
                    probes.segment = None
                    seg.seconds = time.perf_counter() - start
                    seg.queue = queue_counts(before, bridge.queue.stats())
                    segments.append(seg)
                    print(f"  {mode:5s} rtt {rtt_ms:4.0f} ms: {len(seg.chunks)} chunks, "
                          f"{seg.queue['underruns']} underruns", flush=True)  # fmt: skip
                client.close()
            except BaseException as error:
                errors.append(error)
            finally:
                done.set()

        # Threads first (they inherit this thread's policy at creation; the controller resets).
        thread = threading.Thread(target=controller, name="bench-controller", daemon=True)
        if options.sched == "fifo":
            sched = use_fifo_scheduling()
        info["scheduling"] = sched
        probes.attach(bridge)
        thread.start()

        def on_tick(result: Any) -> None:
            seg = probes.segment
            if seg is not None:
                if result.motion.value == "holding":
                    seg.hold_ticks += 1
                for fault in result.new_faults:
                    seg.faults[fault.value] += 1

        while not done.is_set():
            try:
                bridge.run(None, on_tick=on_tick, until=done.is_set, handle_signals=False)
            except BridgeError as error:  # an e-stop is a result: note it, recover at rest
                seg = probes.segment
                text = f"{type(error).__name__}: {bridge.stop_fault}"
                if seg is not None:
                    seg.estops.append(text)
                info.setdefault("estops", []).append(text)
                time.sleep(0.2)
                try:
                    bridge.recover()
                    bridge.activate()
                except BridgeError as failed:  # not at rest, or the arm will not come back
                    info["aborted"] = f"no recovery after {text}: {failed}"
                    abort.set()
                    break
                probes.attach_smoother(bridge)
        thread.join(60)
        if options.sched == "fifo":
            _default_scheduling()
        if errors:
            raise errors[0]
    finally:
        probes.detach()
        if arm is not None:
            arm.close()
        _stop_server(server)
    policy_side = policy_components(options)
    return {
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()},
        "machine": {"cpus": os.cpu_count(), "load_before": load_before},
        "period_ms": PERIOD_S * 1e3,
        "info": info,
        "configs": [summarize(s, options.cycles) for s in segments],
        "components_us": {**policy_side, **probes.summary()},
        "_raw": {
            "latency_ms": {
                f"{s.mode}@{s.rtt_ms:g}": [c.latency_s * 1e3 for c in s.chunks] for s in segments
            },
            "jitter_us": {
                f"{s.mode}@{s.rtt_ms:g}": (
                    np.abs(np.diff(s.tick_start.values) - 0.005) * 1e6
                ).tolist()
                for s in segments
            },
        },
    }


def policy_components(options: Options) -> dict[str, dict[str, float]]:
    """The policy side's pieces on the served models, here, one torch thread, interleaved."""
    import torch

    from cueflow_rt.bench.e2e_server import build_predictor
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.grounding.system2 import CueReady, ground_instruction
    from cueflow_rt.integrate import sample_chunk
    from cueflow_rt.policy.protocol import Observation
    from cueflow_rt.steer.adapter import cue_config_for
    from cueflow_rt.steer.rtc import RtcInputs
    from cueflow_rt.steer.sampling import SteeredSampler

    torch.set_num_threads(1)
    predictor = build_predictor(options.base, options.adapter, tiny=options.tiny)
    c = predictor.base.config
    frame, instruction = _scene_first_frame()
    view = _policy_view(frame, c.image_size)
    transform = c.image_transform(frame.shape[1], frame.shape[0])
    backend = OfflineBackend()
    cue_config = cue_config_for(predictor.adapter)  # the format the adapter was trained on
    grounded = ground_instruction(frame, instruction, backend, transform, cue_config)
    if not isinstance(grounded, CueReady):
        raise RuntimeError(f"the benchmark's scene did not ground: {grounded}")
    images = torch.as_tensor(np.stack([view] * c.num_cameras)).permute(0, 3, 1, 2)[None]
    tokens, mask = predictor.tokenizer([grounded.prompt])
    obs = Observation(images.contiguous(), torch.zeros(1, c.state_dim), tokens, mask)
    cue = torch.as_tensor(np.asarray(grounded.cue, np.float32))[None]
    noise = torch.randn(1, c.horizon, c.action_dim, generator=torch.Generator().manual_seed(0))
    unsteered = SteeredSampler(predictor.base, None, "rust")
    steered = predictor.sampler
    leftover = torch.zeros(1, c.horizon, c.action_dim)
    d = min(2, c.horizon // 2)
    rtc = RtcInputs(leftover, d, max(1, d))
    zeros = np.zeros((1, c.horizon, c.action_dim), np.float32)
    steered_rtc_unsteered = SteeredSampler(predictor.base, None, "rust")

    def prefix() -> None:
        with torch.no_grad():
            predictor.base.encode_prefix(obs)

    tasks: dict[str, Callable[[], object]] = {
        "grounding_system2": lambda: ground_instruction(
            frame, instruction, backend, transform, cue_config
        ),
        "prefix_encoding": prefix,
        "sampling_unsteered": lambda: unsteered.sample(obs, None, noise),
        "sampling_steered": lambda: steered.sample(obs, cue, noise),
        "sampling_unsteered_rtc": lambda: steered_rtc_unsteered.sample(obs, None, noise, rtc=rtc),
        "sampling_steered_rtc": lambda: steered.sample(obs, cue, noise, rtc=rtc),
        "rust_integrator": lambda: sample_chunk(zeros, c.num_steps, lambda x, tau: zeros),
    }
    samples: dict[str, list[float]] = {k: [] for k in tasks}
    for fn in tasks.values():  # warm-up
        fn()
    reps = {k: (max(1, options.component_reps // 10) if k == "grounding_system2" else
                options.component_reps) for k in tasks}  # fmt: skip
    t_start = time.perf_counter()
    for i in range(options.component_reps):
        if i > 0 and time.perf_counter() - t_start > options.component_budget_s:
            break  # a loaded machine: fewer rounds (each row says its n)
        for name, fn in _rotated(list(tasks.items()), i):
            if i < reps[name]:
                t0 = time.perf_counter()
                fn()
                samples[name].append(time.perf_counter() - t0)
    return {k: percentiles(v, 1e6) for k, v in samples.items()}


def _rotated(items: list[Any], i: int) -> Iterator[Any]:
    k = i % len(items)
    yield from items[k:] + items[:k]


# --- reporting --------------------------------------------------------------------------------


def _f(x: float, digits: int = 1) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def markdown(results: dict[str, Any]) -> str:
    o = results["options"]
    lines = [
        f"End-to-end at 15 Hz: {o['cycles']} action periods per configuration, "
        f"{results['machine']['cpus']} CPUs (load before {results['machine']['load_before'][0]:.1f}), "
        f"bus {o['bus']}, tick under {results['info'].get('scheduling', '?')}, producer threads "
        f"under {results['info'].get('producer_scheduling', '?')}, "
        f"H = {results['info'].get('horizon', '?')}.",
        "",
        "| RTT ms | mode | chunks (RTC, expired) | obs→chunk p50 / p99 / max ms | server infer p50 / p99 ms "
        "| deadline misses | delay steps p50 / max | underruns (+ idle) | stale dropped | hold ticks "
        "| tick jitter p50 / p99 / max µs | tick work p50 / p99 µs | e-stops |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results["configs"]:
        lat, inf, dl = r["latency_ms"], r["server_infer_ms"], r["delay_steps"]
        jit, work = r["tick_jitter_us"], r["tick_work_us"]
        lines.append(
            f"| {r['rtt_ms']:g} | {r['mode']} | {r['chunks']} ({r['chunks_rtc']}, "
            f"{r['chunks'] - r['chunks_accepted']}) | "
            f"{_f(lat['p50'])} / {_f(lat['p99'])} / {_f(lat['max'])} | "
            f"{_f(inf['p50'])} / {_f(inf['p99'])} | {r['deadline_misses']} / {r['chunks']} | "
            f"{_f(dl['p50'], 0)} / {_f(dl['max'], 0)} | {r['underruns']} "
            f"(+{r['queue'].get('idle_steps', 0)}) | "
            f"{r['queue'].get('stale_steps_dropped', 0)} | {r['hold_ticks']} | "
            f"{_f(jit['p50'], 0)} / {_f(jit['p99'], 0)} / {_f(jit['max'], 0)} | "
            f"{_f(work['p50'], 0)} / {_f(work['p99'], 0)} | {len(r['estops'])} |"
        )
    lines += [
        "",
        "Underruns: steps that passed with nothing planned; (+ idle): steps held after the "
        "queue was reset (an e-stop's recovery) until a chunk was accepted again, which are "
        "late steps too. Expired: chunks whose every action was for a step already run.",
    ]
    first = results["info"].get("first_request_ms")
    if first is not None:
        lines += ["", f"First request of the task (System 2 grounding + first chunk, over the "
                      f"wire): {first:.1f} ms."]  # fmt: skip
    lines += ["", "| component | n | p50 µs | p99 µs | max µs |", "|---|---:|---:|---:|---:|"]
    for name, p in results["components_us"].items():
        lines.append(f"| {name} | {p['n']} | {_f(p['p50'])} | {_f(p['p99'])} | {_f(p['max'])} |")
    lines += ["", "Targets (reported, not asserted):"]
    lines += [f"- {t}" for t in targets(results)]
    return "\n".join(lines) + "\n"


def targets(results: dict[str, Any]) -> list[str]:
    out = []
    by = {(r["rtt_ms"], r["mode"]): r for r in results["configs"]}
    for mode in ("rtc", "async"):
        r = by.get((0.0, mode))
        if r is not None:
            ok = r["latency_ms"]["p99"] < 66.0 and r["deadline_misses"] == 0
            out.append(
                f"0 ms, {mode}: obs→chunk p99 {_f(r['latency_ms']['p99'])} ms (< 66), "
                f"{r['deadline_misses']} deadline misses (0): {'met' if ok else 'NOT met'}"
            )
    for rtt in (40.0, 80.0):
        r = by.get((rtt, "rtc"))
        if r is not None:
            late = r["underruns"] + r["queue"].get("idle_steps", 0)
            ok = late == 0
            out.append(
                f"{rtt:g} ms, rtc: {late} steps with nothing planned (underruns + idle) (0): "
                f"{'met' if ok else 'NOT met'}"
            )
    if results["configs"]:
        worst = max(r["tick_jitter_us"]["p99"] for r in results["configs"])
        out.append(
            f"tick jitter p99, worst configuration: {_f(worst, 0)} µs (< 1000): "
            f"{'met' if worst < 1000 else 'NOT met'}"
        )
    return out


def write_outputs(results: dict[str, Any], out: Path) -> str:
    """results.json, table.md, latency_hist.png, tick_jitter_hist.png; returns the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    raw = results["_raw"]
    report = {k: v for k, v in results.items() if k != "_raw"}
    (out / "results.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    (out / "raw.json").write_text(json.dumps(raw) + "\n")
    table = markdown(results)
    (out / "table.md").write_text(table)
    rtts = sorted({r["rtt_ms"] for r in results["configs"]})
    for key, name, unit, fname in (
        ("latency_ms", "observation → chunk", "ms", "latency_hist.png"),
        ("jitter_us", "200 Hz tick period jitter", "µs", "tick_jitter_hist.png"),
    ):
        fig, axes = plt.subplots(1, max(1, len(rtts)), figsize=(5 * max(1, len(rtts)), 3.6),
                                 squeeze=False)  # fmt: skip
        for ax, rtt in zip(axes[0], rtts, strict=False):
            for r in results["configs"]:
                if r["rtt_ms"] != rtt:
                    continue
                values = raw[key].get(f"{r['mode']}@{rtt:g}", [])
                if values:
                    ax.hist(values, bins=50, histtype="step", label=r["mode"], log=True)
            if key == "latency_ms":
                ax.axvline(PERIOD_S * 1e3, color="k", ls="--", lw=0.8, label="one period")
            ax.set_title(f"{name}, RTT {rtt:g} ms")
            ax.set_xlabel(unit)
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
    return table


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="cueflow bench e2e", description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=1000, help="action periods per configuration")
    parser.add_argument("--rtt-ms", type=float, nargs="+", default=[0.0, 40.0, 80.0])
    parser.add_argument("--modes", nargs="+", default=list(MODES), help=f"of {MODES}")
    parser.add_argument("--execution-horizon", type=int, help="sync mode's s (default H / 2)")
    parser.add_argument("--base", type=Path)
    parser.add_argument("--adapter", type=Path)
    parser.add_argument("--tiny", action="store_true", help="a tiny untrained model (tests)")
    parser.add_argument("--bus", choices=("udp_multicast", "virtual"), default="udp_multicast")
    parser.add_argument("--sched", choices=("fifo", "other"), default="fifo")
    parser.add_argument("--component-reps", type=int, default=50)
    parser.add_argument("--component-budget-s", type=float, default=180.0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_e2e"))
    parser.add_argument(
        "--render", type=Path, metavar="DIR", help="re-render DIR's table and plots, run nothing"
    )
    args = parser.parse_args(argv)
    if args.render is not None:
        saved = json.loads((args.render / "results.json").read_text())
        saved["_raw"] = json.loads((args.render / "raw.json").read_text())
        print(write_outputs(saved, args.render))
        return 0
    options = Options(
        cycles=args.cycles, rtt_ms=tuple(args.rtt_ms), modes=tuple(args.modes),
        execution_horizon=args.execution_horizon, base=args.base, adapter=args.adapter,
        tiny=args.tiny, bus=args.bus, sched=args.sched, component_reps=args.component_reps,
        component_budget_s=args.component_budget_s,
    )  # fmt: skip
    try:
        options.check()
    except BenchConfigError as error:
        parser.error(str(error))
    if options.bus == "udp_multicast" and os.environ.get(_NETNS_ENV) != "1":
        status = _reexec_in_private_netns(argv)
        if status is None:
            print("cannot create a private network namespace (unshare -n) for the emulator's "
                  "udp_multicast bus; pass --bus virtual", file=sys.stderr)  # fmt: skip
            return 1
        return status
    results = run(options)
    print(write_outputs(results, args.out))
    print(
        f"written to {args.out}/ (results.json, table.md, latency_hist.png, tick_jitter_hist.png)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
