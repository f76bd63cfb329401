"""The chunk scheduler on its own, over a real ChunkQueue whose steps a fake clock advances: the
stamp, when it asks, every real-time-chunking field, and the edges (first chunk, refused and
expired replies, flush, lost link, a reply older than the queue's plan, sync mode)."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt._rust import ChunkQueue, CueflowError
from cueflow_rt.runtime.rtc_fields import rtc_request
from cueflow_rt.runtime.scheduler import (
    Arrival,
    ChunkScheduler,
    Mode,
    Request,
    SchedulerConfig,
    SchedulerError,
    rtc_execution_horizon,
    steady_spacing,
)

H = 16
F32 = npt.NDArray[np.float32]


class StepClock:
    """Fake time on the queue's step axis: ``advance(n)`` lets n action steps run."""

    def __init__(self, queue: ChunkQueue) -> None:
        self.queue = queue

    def advance(self, steps: int) -> None:
        for _ in range(steps):
            self.queue.pop()


def chunk(tag: int, horizon: int = H) -> F32:
    """Row i of chunk ``tag`` is ``tag * 100 + i`` in every value: rows name themselves."""
    rows = tag * 100.0 + np.arange(horizon, dtype=np.float32)
    return np.repeat(rows[:, None], 7, axis=1).astype(np.float32)


def setup(mode: Mode = Mode.RTC, s: int = 8, **kw: int) -> tuple[ChunkScheduler, ChunkQueue,
                                                                 StepClock]:  # fmt: skip
    queue = ChunkQueue(np.zeros(7, np.float32))
    return ChunkScheduler(SchedulerConfig(H, s, mode, **kw)), queue, StepClock(queue)


def reply(sched: ChunkScheduler, queue: ChunkQueue, request: Request, tag: int) -> str:
    """The reply to ``request`` arrives now: pushed unless the scheduler drops it."""
    if sched.arrived(request) is Arrival.DISCARDED_STALE:
        return "discarded_stale"
    stamp = sched.stamp(request, queue)
    result = queue.push(sched.rows(chunk(tag)), stamp)
    sched.pushed(request, result, queue, stamp)
    return str(result.status)


def test_the_first_request_is_stamped_now_and_plain() -> None:
    sched, queue, clock = setup()
    clock.advance(3)  # held before any chunk
    assert sched.due(queue.next_step, queue.buffered_steps)
    first = sched.capture(queue)
    assert first.k_obs == 3 == queue.next_step
    assert first.fields == {} and first.rtc_delay == -1  # nothing planned: nothing to inpaint
    assert not sched.due(99, 0) and sched.in_flight == 1  # one in flight at a time
    with pytest.raises(SchedulerError, match="in flight"):
        sched.capture(queue)


def test_after_an_accepted_chunk_it_asks_s_minus_d_steps_after_the_capture() -> None:
    sched, queue, clock = setup(s=8)
    request = sched.capture(queue)
    clock.advance(2)  # two steps run while it is out
    assert reply(sched, queue, request, 0) == "accepted"
    assert queue.last_delay == 2
    assert sched.next_capture_step == 0 + 8 - 2 and sched.steps_until_due(0) == 6
    assert not sched.due(5, queue.buffered_steps) and sched.due(6, queue.buffered_steps)
    # On a wall clock: six action periods after the capture's time.
    assert sched.next_capture_time(10.0, 0, 0.5) == 13.0
    # The chunk lands as the arm reaches row s = 8 of this one: rows 2..7 run from it.
    assert steady_spacing(8, 2) == 6


def test_the_delay_never_pushes_the_next_capture_before_the_next_step() -> None:
    sched, queue, clock = setup(s=2)
    request = sched.capture(queue)
    clock.advance(5)
    assert reply(sched, queue, request, 0) == "accepted"
    assert sched.next_capture_step == 0 + 2 - 1  # d capped at s - 1
    assert steady_spacing(2, 5) == 5  # with one in flight: never below the delay


@pytest.mark.parametrize("late", [H + 1, H])
def test_a_refused_reply_leaves_the_cadence_at_every_step(late: int) -> None:
    sched, queue, clock = setup()
    request = sched.capture(queue)
    clock.advance(late)  # every action is for a step already run
    assert reply(sched, queue, request, 0) == "rejected_expired"
    assert sched.next_capture_step == request.k_obs + 1 and sched.accepted == 0
    assert sched.due(queue.next_step, 0)
    assert sched.next_capture_time(10.0, request.k_obs, 0.5) == 10.5  # the next action step


def test_rtc_fields_are_the_padded_plan_its_real_steps_the_delay_and_s() -> None:
    sched, queue, clock = setup(s=8)
    first = sched.capture(queue)
    clock.advance(3)
    reply(sched, queue, first, 1)  # plan: chunk 1, rows 3.. for steps 3..15
    clock.advance(4)  # steps 3..6 ran: rows 7..15 of chunk 1 are left (9 real steps)
    request = sched.capture(queue)
    f = request.fields
    assert request.k_obs == 7
    assert f["rtc/leftover"].shape == (H, 7) and f["rtc/leftover"].dtype == np.float32
    np.testing.assert_array_equal(f["rtc/leftover"][:9], chunk(1)[7:])
    np.testing.assert_array_equal(f["rtc/leftover"][9:], np.repeat(chunk(1)[-1:], H - 9, 0))
    assert int(f["rtc/real_steps"]) == 9
    assert int(f["rtc/delay_steps"]) == 3 == request.rtc_delay  # the queue's recent max
    assert int(f["rtc/execution_horizon"]) == 7 == H - 9  # steps chunk 1 ran since its capture
    # What the server reads back: the real rows only, d and s as sent.
    parsed = rtc_request(dict(f))
    assert parsed is not None
    np.testing.assert_array_equal(parsed.leftover, chunk(1)[7:])
    assert (parsed.delay_steps, parsed.execution_horizon) == (3, 7)


def test_rtc_delay_is_the_max_of_recent_delays_capped_at_half_the_horizon() -> None:
    sched, queue, clock = setup(s=1)
    for late in (H - 1, 1):  # a long delay (expired? no: one action left), then a short one
        request = sched.capture(queue)
        clock.advance(late)
        reply(sched, queue, request, late)
    assert queue.max_recent_delay == H - 1
    request = sched.capture(queue)
    assert request.rtc_delay == H // 2  # d <= H / 2: some s with d <= s <= H - d exists


@pytest.mark.parametrize(
    ("real", "delay", "expected"),
    [(9, 3, 7), (16, 0, 1), (16, 2, 2), (1, 4, 12), (3, 8, 8), (12, 2, 4)],
)
def test_rtc_execution_horizon_is_clipped_into_the_rtc_bounds(
    real: int, delay: int, expected: int
) -> None:
    s = rtc_execution_horizon(H, real, delay)
    assert s == expected and max(1, delay) <= s <= H - delay


def test_drop_rtc_leftover_makes_the_next_request_plain_once() -> None:
    sched, queue, _ = setup()
    reply(sched, queue, sched.capture(queue), 0)
    sched.drop_rtc_leftover()
    plain = sched.capture(queue)
    assert plain.fields == {}
    reply(sched, queue, plain, 1)
    assert "rtc/leftover" in sched.capture(queue).fields


def test_async_mode_sends_no_rtc_fields() -> None:
    sched, queue, _ = setup(Mode.ASYNC)
    reply(sched, queue, sched.capture(queue), 0)
    assert sched.capture(queue).fields == {}


def test_a_reply_in_flight_across_a_flush_is_dropped_even_with_a_fresh_stamp() -> None:
    sched, queue, clock = setup()
    reply(sched, queue, sched.capture(queue), 0)
    clock.advance(2)
    request = sched.capture(queue)  # captured in the same step as the flush below
    queue.flush()
    sched.flush()
    # The queue alone would take it: its stamp is not older than the flush.
    probe = ChunkQueue(np.zeros(7, np.float32))
    StepClock(probe).advance(request.k_obs)
    probe.flush()
    assert probe.push(chunk(9), request.k_obs).accepted
    # The scheduler drops it, and asks again at once.
    assert reply(sched, queue, request, 1) == "discarded_stale"
    assert queue.stats().chunks_accepted == 1 and queue.buffered_steps == 0
    assert sched.in_flight == 0 and sched.due(queue.next_step, 0)
    # A wall-clock driver still waits one action period: never faster than the action rate.
    assert sched.next_capture_time(10.0, request.k_obs, 0.5) == 10.5
    fresh = sched.capture(queue)
    assert fresh.fields == {}  # the flush left nothing to inpaint
    assert reply(sched, queue, fresh, 2) == "accepted"


def test_a_lost_link_voids_what_was_in_flight_and_asks_at_once() -> None:
    sched, queue, clock = setup()
    reply(sched, queue, sched.capture(queue), 0)
    request = sched.capture(queue)
    sched.link_lost()
    assert sched.in_flight == 0 and sched.due(queue.next_step, queue.buffered_steps)
    clock.advance(1)
    again = sched.capture(queue)  # after the reconnection: the plan is still there
    assert "rtc/leftover" in again.fields
    assert reply(sched, queue, request, 1) == "discarded_stale"  # a late answer, never queued
    assert reply(sched, queue, again, 2) == "accepted"


def test_a_reply_older_than_the_queues_plan_is_refused_and_keeps_the_newer_cadence() -> None:
    sched, queue, clock = setup(s=8, max_in_flight=2)
    old = sched.capture(queue)
    clock.advance(1)
    new = sched.capture(queue)
    assert sched.in_flight == 2 and not sched.due(queue.next_step, 0)
    clock.advance(1)
    assert reply(sched, queue, new, 1) == "accepted"  # the newer one is in first
    assert sched.next_capture_step == new.k_obs + 8 - 1
    assert reply(sched, queue, old, 0) == "rejected_older"
    assert sched.next_capture_step == new.k_obs + 8 - 1  # the refusal changes nothing
    np.testing.assert_array_equal(queue.leftover().actions[0], chunk(1)[1])


def test_sync_mode_asks_when_the_plan_ran_out_and_keeps_s_rows() -> None:
    sched, queue, clock = setup(Mode.SYNC, s=4)
    assert sched.due(queue.next_step, queue.buffered_steps)
    request = sched.capture(queue)
    assert request.fields == {}
    clock.advance(1)
    assert reply(sched, queue, request, 0) == "accepted"
    # The first s rows, stamped at arrival: the arm held still meanwhile, none is stale.
    assert queue.buffered_steps == 4 and queue.pop().action[0] == 0.0
    assert not sched.due(queue.next_step, queue.buffered_steps)
    clock.advance(3)
    assert sched.due(queue.next_step, queue.buffered_steps)


def test_sync_mode_on_a_wall_clock_observes_when_the_kept_rows_run_out() -> None:
    sched, queue, clock = setup(Mode.SYNC, s=4)
    request = sched.capture(queue)
    clock.advance(2)  # two steps of round trip, held: nothing was planned
    assert sched.stamp(request, queue) == request.k_obs + 2
    assert reply(sched, queue, request, 0) == "accepted"
    assert queue.buffered_steps == 4  # row 0 runs next: the arm has not moved since the capture
    # The next capture: when those s rows end, d + s steps after this one's.
    assert sched.steps_until_due(request.k_obs) == 6
    assert sched.next_capture_time(10.0, request.k_obs, 0.5) == 13.0
    clock.advance(queue.buffered_steps)
    assert queue.next_step == request.k_obs + 6 and sched.due(queue.next_step, 0)


def test_lockstep_cadence_and_rtc_s_match_the_rule_for_every_delay() -> None:
    """A constant delay d, one request in flight, replies d steps after their capture: captures
    are ``steady_spacing(s, d)`` apart, every step after the first chunk runs a planned action,
    and each RTC request's s is that spacing (its leftover the previous chunk's tail)."""
    for s in (1, 4, 8):
        for d in range(0, 6):
            sched, queue, _ = setup(s=s)
            pending: tuple[int, Request, int] | None = None
            captures: list[Request] = []
            for step in range(60):
                if pending is not None and pending[0] <= step:
                    assert reply(sched, queue, pending[1], pending[2]) == "accepted"
                    pending = None
                if sched.due(step, queue.buffered_steps):
                    captures.append(sched.capture(queue))
                    tag = len(captures)
                    if d == 0:
                        reply(sched, queue, captures[-1], tag)
                    else:
                        pending = (step + d, captures[-1], tag)
                popped = queue.pop()
                assert step < d or popped.status == "executed", (s, d, step)
            spacing = steady_spacing(s, d)
            gaps = {b.k_obs - a.k_obs for a, b in itertools.pairwise(captures)}
            assert gaps == {spacing}, (s, d, gaps)
            for request in captures[2:]:  # from the third on: d is in the queue's history
                assert request.rtc_delay == d
                assert int(request.fields["rtc/execution_horizon"]) == spacing
                assert int(request.fields["rtc/real_steps"]) == H - spacing


def test_bad_configurations_are_typed_errors() -> None:
    for kw in ({"horizon": 0, "execution_horizon": 1}, {"horizon": 8, "execution_horizon": 9},
               {"horizon": 8, "execution_horizon": 0},
               {"horizon": 8, "execution_horizon": 4, "max_in_flight": 0}):  # fmt: skip
        with pytest.raises(SchedulerError) as caught:
            SchedulerConfig(**kw)  # type: ignore[arg-type]
        assert isinstance(caught.value, CueflowError)
