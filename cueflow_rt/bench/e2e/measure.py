"""What one configuration collects (per-chunk records, tick series) and its summary figures."""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import QueueStats
from cueflow_rt.bench.e2e.jerk import ExecutedPlan
from cueflow_rt.bench.e2e.options import PERIOD_S, BenchResultError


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


@dataclass(frozen=True)
class ConfigSummary:
    """One configuration's figures, as the table and ``results.json`` give them."""

    rtt_ms: float
    mode: str
    cycles: int
    seconds: float
    chunks: int
    chunks_rtc: int  # the server took the RTC path
    latency_ms: dict[str, float]  # obs -> chunk, the injected round trip included
    server_infer_ms: dict[str, float]
    deadline_misses: int  # chunks later than one action period
    chunks_accepted: int
    delay_steps: dict[str, float]  # every chunk's, rejected (expired) ones included
    rtc_delay_asked: dict[str, float]
    queue: dict[str, int]  # the queue's counts over the configuration
    underruns: int
    hold_ticks: int
    faults: dict[str, int]
    estops: tuple[str, ...]
    producer_errors: tuple[str, ...]  # what ended the producer early
    tick_jitter_us: dict[str, float]
    tick_work_us: dict[str, float]
    # Joint jerk of the executed 15 Hz plan across chunk boundaries (rad/s³), and the largest
    # away from any boundary, for scale. None in a run saved before jerk was measured.
    boundary_jerk: dict[str, float] | None = None
    interior_jerk_max: float | None = None

    def to_json(self) -> dict[str, object]:
        """The ``results.json`` entry (the jerk keys only where they were measured)."""
        out: dict[str, object] = {
            f.name: getattr(self, f.name) for f in fields(self) if f.name not in _JERK_KEYS
        }
        out["estops"], out["producer_errors"] = list(self.estops), list(self.producer_errors)
        if self.boundary_jerk is not None:
            out["boundary_jerk"] = self.boundary_jerk
        if self.interior_jerk_max is not None:
            out["interior_jerk_max"] = self.interior_jerk_max
        return out

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> ConfigSummary:
        """An entry of a saved ``results.json``; a key the summary does not know is an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(saved) - known)
        if unknown:
            raise BenchResultError(f"a saved configuration has unknown keys {unknown}")
        values = dict(saved)
        values["estops"] = tuple(saved.get("estops", ()))
        values["producer_errors"] = tuple(saved.get("producer_errors", ()))
        try:
            return cls(**values)
        except TypeError as error:  # a key missing
            raise BenchResultError(f"a saved configuration is incomplete: {error}") from error


_JERK_KEYS = ("boundary_jerk", "interior_jerk_max")


def summarize(seg: Segment, cycles: int) -> ConfigSummary:
    lat = np.array([c.latency_s for c in seg.chunks])
    starts = seg.tick_start.values
    jitter = np.abs(np.diff(starts) - 0.005) if starts.size > 1 else np.zeros(0)
    accepted = [c for c in seg.chunks if c.status == "accepted"]
    return ConfigSummary(
        rtt_ms=seg.rtt_ms,
        mode=seg.mode,
        cycles=cycles,
        seconds=seg.seconds,
        chunks=len(seg.chunks),
        chunks_rtc=sum(c.rtc for c in seg.chunks),
        latency_ms=percentiles(lat, 1e3),
        server_infer_ms=percentiles([c.server_infer_ms for c in seg.chunks]),
        deadline_misses=int((lat > PERIOD_S).sum()),
        chunks_accepted=len(accepted),
        delay_steps=percentiles([c.delay_steps for c in seg.chunks]),
        rtc_delay_asked=percentiles([c.rtc_delay for c in seg.chunks if c.rtc_delay >= 0]),
        queue=dict(seg.queue),
        underruns=seg.queue.get("underruns", 0),
        hold_ticks=seg.hold_ticks,
        faults=dict(seg.faults),
        estops=tuple(seg.estops),
        producer_errors=tuple(seg.errors),
        tick_jitter_us=percentiles(jitter, 1e6),
        tick_work_us=percentiles(seg.tick_work.values, 1e6),
        boundary_jerk=percentiles(seg.plan.boundary_jerk(seg.end_step, PERIOD_S)),
        interior_jerk_max=seg.plan.interior_jerk(seg.end_step, PERIOD_S),
    )
