"""Deadline pacing with a fake clock (libfranka's test idea: iterations that take 0, 2, 1, 3,
5 ms and one that overruns): ticks start on the deadlines, a late one skips what it missed and
never bursts, and the skipped deadlines are counted."""

from __future__ import annotations

import math

import pytest

from cueflow_rt.arm.pacing import deadlines

PERIOD = 0.005


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds


def run(work_ms: list[float]) -> tuple[list[float], list[int]]:
    clock = FakeClock()
    overruns: list[int] = []
    starts = []
    pacer = deadlines(clock, PERIOD, overruns.append, sleep=clock.sleep)
    for work in work_ms:
        next(pacer)
        starts.append(clock.now)
        clock.now += work / 1000.0
    return starts, overruns


def test_ticks_start_on_their_deadlines_whatever_the_work() -> None:
    starts, overruns = run([0, 2, 1, 3, 5, 0, 4.9])
    assert starts == pytest.approx([100.0 + k * PERIOD for k in range(7)])
    assert overruns == []


def test_an_overrun_skips_the_missed_deadlines_instead_of_bursting() -> None:
    starts, overruns = run([1, 17, 1, 1, 1])  # the second tick takes 3.4 periods
    assert overruns == [2]  # the deadlines at +10 and +15 ms are skipped
    # The late tick runs at once (+22 ms, in the +20 ms slot), then the grid resumes: one tick
    # per period slot at most, never several to catch up.
    assert starts[2] == pytest.approx(100.022)
    assert starts[3:] == pytest.approx([100.025, 100.030])
    slots = [math.floor((t - 100.0) / PERIOD + 1e-9) for t in starts]
    assert slots == sorted(set(slots))
