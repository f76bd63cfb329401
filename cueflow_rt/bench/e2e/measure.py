"""What one configuration collects (per-chunk records, tick series) and its summary figures."""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import QueueStats
from cueflow_rt.bench.e2e.jerk import ExecutedPlan
from cueflow_rt.bench.e2e.options import PERIOD_S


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
    plan: ExecutedPlan = field(default_factory=ExecutedPlan)  # what the accepted chunks planned
    end_step: int = 0  # the queue's next step when the configuration ended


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
        # Joint jerk of the executed 15 Hz plan across chunk boundaries (rad/s³), and the
        # largest away from any boundary, for scale.
        "boundary_jerk": percentiles(seg.plan.boundary_jerk(seg.end_step, PERIOD_S)),
        "interior_jerk_max": seg.plan.interior_jerk(seg.end_step, PERIOD_S),
    }
