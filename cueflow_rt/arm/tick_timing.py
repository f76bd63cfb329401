"""Per-tick timing of the control loop: when each tick started and how long its work took.

Preallocated ring buffers (no allocation per tick); summaries on demand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["TickTimer", "TimingSummary"]


@dataclass(frozen=True)
class TimingSummary:
    ticks: int
    work_p50_s: float
    work_p99_s: float
    work_max_s: float
    period_s: float  # nominal
    jitter_p50_s: float  # |actual period - nominal|
    jitter_p99_s: float
    jitter_max_s: float
    overruns: int  # deadlines missed (the pacer skipped ahead instead of bursting)

    def lines(self) -> list[str]:
        us = 1e6
        return [
            f"ticks {self.ticks}, overruns {self.overruns}",
            f"work   p50 {self.work_p50_s * us:8.1f} us  p99 {self.work_p99_s * us:8.1f} us  "
            f"max {self.work_max_s * us:8.1f} us",
            f"jitter p50 {self.jitter_p50_s * us:8.1f} us  p99 {self.jitter_p99_s * us:8.1f} us  "
            f"max {self.jitter_max_s * us:8.1f} us  (period {self.period_s * 1e3:.1f} ms)",
        ]


class TickTimer:
    def __init__(self, period_s: float, capacity: int = 1 << 16) -> None:
        self.period_s = period_s
        self._start: npt.NDArray[np.float64] = np.zeros(capacity)
        self._work: npt.NDArray[np.float64] = np.zeros(capacity)
        self._n = 0
        self.overruns = 0

    def record(self, start: float, work: float) -> None:
        i = self._n % self._start.shape[0]
        self._start[i] = start
        self._work[i] = work
        self._n += 1

    def clear(self) -> None:
        self._n = 0
        self.overruns = 0

    @property
    def ticks(self) -> int:
        return self._n

    def _ordered(self, a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        cap = a.shape[0]
        if self._n <= cap:
            return a[: self._n].copy()
        i = self._n % cap
        return np.concatenate([a[i:], a[:i]])

    def summary(self) -> TimingSummary:
        work = self._ordered(self._work)
        starts = self._ordered(self._start)
        jitter = np.abs(np.diff(starts) - self.period_s) if starts.size > 1 else np.zeros(1)
        if work.size == 0:
            work = np.zeros(1)
        return TimingSummary(
            ticks=self._n,
            work_p50_s=float(np.percentile(work, 50)),
            work_p99_s=float(np.percentile(work, 99)),
            work_max_s=float(work.max()),
            period_s=self.period_s,
            jitter_p50_s=float(np.percentile(jitter, 50)),
            jitter_p99_s=float(np.percentile(jitter, 99)),
            jitter_max_s=float(jitter.max()),
            overruns=self.overruns,
        )
