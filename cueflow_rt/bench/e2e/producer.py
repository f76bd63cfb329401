"""The bridge's producer thread for one configuration: the shipped chunk scheduler
(:class:`~cueflow_rt.runtime.scheduler.ChunkScheduler`, the one the bridge's observation loop
drives) on the wall clock, with the injected round trip around each request."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cueflow_rt.bench.e2e.measure import ChunkRecord, Segment
from cueflow_rt.bench.e2e.options import PERIOD_S, SCHEDULER_MODES
from cueflow_rt.runtime.scheduler import (
    Arrival,
    ChunkScheduler,
    Mode,
    Request,
    SchedulerConfig,
)

SYNC_POLL_S = 0.001  # how often sync mode looks whether the plan ran out


class InferenceLoop:
    """``mode`` is one of the benchmark's modes (``options.MODES``): ``rtc`` (the server's
    declared method), ``guided``, ``trained``, ``async`` or ``sync``. ``s``
    (``execution_horizon``) sets the cadence of every mode, as on the robot."""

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
        self.rtt_s = rtt_s
        self.segment = segment
        scheduling, method = SCHEDULER_MODES[mode]
        config = SchedulerConfig(horizon, execution_horizon, Mode(scheduling), rtc_method=method)
        self.scheduler = ChunkScheduler(config)
        self.stop = threading.Event()

    def _wait_until(self, deadline: float) -> None:
        while not self.stop.is_set():
            left = deadline - time.perf_counter()
            if left <= 0:
                return
            self.stop.wait(min(left, 0.05))

    def _wait_for_due(self) -> None:
        """Sync mode: until the plan ran out (the step does not matter there)."""
        queue = self.bridge.queue
        while not self.stop.is_set() and not self.scheduler.due(
            queue.next_step, queue.buffered_steps
        ):
            time.sleep(SYNC_POLL_S)

    def run(self) -> None:
        next_capture = time.perf_counter()
        while not self.stop.is_set():
            if self.scheduler.config.mode is Mode.SYNC:
                self._wait_for_due()
            else:
                self._wait_until(next_capture)
            if self.stop.is_set():
                return
            t0 = time.perf_counter()
            request = self.scheduler.capture(self.bridge.queue)
            reply = self._ask(request)
            if reply is None:
                return
            self._deliver(request, reply, t0)
            next_capture = self.scheduler.next_capture_time(t0, request.k_obs, PERIOD_S)

    def _ask(self, request: Request) -> dict[str, Any] | None:
        """The request over the link with the injected round trip; None ends the loop."""
        state = np.asarray(self.bridge.queue.hold_target, np.float32)
        obs = {**self.obs, "observation/state": state, **request.fields}
        time.sleep(self.rtt_s / 2)
        try:
            reply = self.infer(obs)
        except Exception as error:  # the link or the server: a result, and the loop's end
            self.scheduler.link_lost()
            self.segment.errors.append(f"{type(error).__name__}: {error}")
            return None
        time.sleep(self.rtt_s / 2)
        return reply

    def _deliver(self, request: Request, reply: dict[str, Any], t0: float) -> None:
        if self.scheduler.arrived(request) is not Arrival.PUSH:
            return
        chunk = self.scheduler.rows(np.asarray(reply["actions"], dtype=np.float32))
        stamp = self.scheduler.stamp(request, self.bridge.queue)
        result = self.bridge.push_chunk(chunk, stamp)
        t1 = time.perf_counter()
        self.scheduler.pushed(request, result, self.bridge.queue, stamp)
        if result.accepted:
            self.segment.plan.accept(stamp, int(result.delay_steps), chunk)
        self.segment.chunks.append(
            ChunkRecord(
                request.k_obs,
                t1 - t0,
                float(reply.get("server_timing", {}).get("infer_ms", math.nan)),
                int(result.delay_steps),
                str(result.status),
                bool(reply.get("rtc", False)),
                request.rtc_delay,
            )
        )
