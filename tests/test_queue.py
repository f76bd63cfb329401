"""The action-chunk queue from Python: API, hand-computed blends, sampling and typed errors."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt import ArrayLayoutError, CueflowError, NonFiniteError, QueueMisuseError
from cueflow_rt._rust import BlendPolicy, ChunkQueue

F32 = npt.NDArray[np.float32]
HOLD = np.array([0.5, -0.5], dtype=np.float32)


def stamped(k_obs: int, horizon: int, chunk_id: float) -> F32:
    """Action i is (k_obs + i, chunk_id): the step it is meant for and who sent it."""
    steps = np.arange(k_obs, k_obs + horizon, dtype=np.float32)
    return np.stack([steps, np.full(horizon, chunk_id, dtype=np.float32)], axis=1)


def const(horizon: int, a: float, b: float) -> F32:
    return np.tile(np.array([a, b], dtype=np.float32), (horizon, 1))


def snapshot(q: ChunkQueue) -> tuple[object, ...]:
    left = q.leftover()
    return (
        repr(q.stats()),
        q.next_step,
        q.buffered_steps,
        left.start_step,
        left.actions.tobytes(),
        q.hold_target.tobytes(),
        tuple(q.recent_delays()),
        q.blend,
    )


def test_construction_and_properties() -> None:
    q = ChunkQueue(HOLD)
    assert q.action_dim == 2
    assert q.blend == BlendPolicy.replace(), "Replace is the documented default"
    assert q.interpolation == "linear"
    assert q.delay_history == 16
    assert (q.next_step, q.buffered_steps, q.last_delay, q.max_recent_delay) == (0, 0, None, None)
    np.testing.assert_array_equal(q.hold_target, HOLD)
    assert q.hold_target.dtype == np.float32
    q2 = ChunkQueue(HOLD, blend=BlendPolicy.crossfade(4), interpolation="hold", delay_history=3)
    assert (q2.blend.kind, q2.blend.steps, q2.interpolation, q2.delay_history) == (
        "crossfade",
        4,
        "hold",
        3,
    )
    assert "ChunkQueue(action_dim=2" in repr(q)


def test_blend_policy_objects() -> None:
    w = BlendPolicy.weighted_average()
    assert (w.kind, w.steps) == ("weighted_average", None)
    assert w.old_weight == pytest.approx(0.3) and w.new_weight == pytest.approx(0.7)
    assert BlendPolicy.replace().kind == "replace"
    assert BlendPolicy.crossfade(3) == BlendPolicy.crossfade(3)
    assert BlendPolicy.crossfade(3) != BlendPolicy.crossfade(2)
    assert repr(BlendPolicy.crossfade(3)) == "BlendPolicy.crossfade(3)"
    bad_policies: list[Callable[[], BlendPolicy]] = [
        lambda: BlendPolicy.crossfade(0),
        lambda: BlendPolicy.weighted_average(-1.0, 1.0),
        lambda: BlendPolicy.weighted_average(0.0, 0.0),
        lambda: BlendPolicy.weighted_average(math.nan, 1.0),
    ]
    for bad in bad_policies:
        with pytest.raises(QueueMisuseError):
            bad()


@pytest.mark.parametrize(
    ("hold", "kwargs", "error"),
    [
        (HOLD.astype(np.float64), {}, ArrayLayoutError),
        ([0.5, -0.5], {}, ArrayLayoutError),
        (HOLD.reshape(1, 2), {}, ArrayLayoutError),
        (np.zeros(0, np.float32), {}, QueueMisuseError),
        (np.array([0.0, np.nan], np.float32), {}, NonFiniteError),
        (HOLD, {"interpolation": "cubic"}, QueueMisuseError),
        (HOLD, {"delay_history": 0}, QueueMisuseError),
    ],
)
def test_construction_errors_are_typed(
    hold: object, kwargs: dict[str, object], error: type[CueflowError]
) -> None:
    with pytest.raises(error) as info:
        ChunkQueue(hold, **kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, CueflowError)


def test_steps_execute_in_order_then_hold_and_count_underruns() -> None:
    q = ChunkQueue(HOLD)
    idle = q.pop()
    assert (idle.step, idle.status) == (0, "idle")
    np.testing.assert_array_equal(idle.action, HOLD)
    r = q.push(stamped(1, 3, 1.0), 1)
    assert (r.status, r.accepted, r.delay_steps, r.applied_steps, r.start_step) == (
        "accepted",
        True,
        0,
        3,
        1,
    )
    for step in (1, 2, 3):
        p = q.pop()
        assert (p.step, p.status) == (step, "executed")
        np.testing.assert_array_equal(p.action, [step, 1.0])
    for step in (4, 5):
        p = q.pop()
        assert (p.step, p.status) == (step, "underrun")
        np.testing.assert_array_equal(p.action, [3.0, 1.0])
    s = q.stats()
    assert (s.steps_consumed, s.steps_executed, s.underruns, s.idle_steps, s.max_gap) == (
        6,
        3,
        2,
        1,
        2,
    )
    assert (s.chunks_accepted, s.chunks_rejected) == (1, 0)


def test_stale_actions_are_dropped_by_consumed_steps_and_delays_recorded() -> None:
    q = ChunkQueue(HOLD, delay_history=2)
    for _ in range(5):
        q.pop()
    r = q.push(stamped(2, 8, 1.0), 2)
    assert (r.delay_steps, r.stale_dropped, r.applied_steps, r.start_step) == (3, 3, 5, 5)
    np.testing.assert_array_equal(q.pop().action, [5.0, 1.0])
    q.push(stamped(6, 8, 2.0), 6)
    q.pop()
    q.push(stamped(5, 8, 3.0), 5)  # older than the applied chunk: rejected, delay still measured
    assert q.recent_delays() == [0, 2], "a window of 2: the first delay (3) has aged out"
    assert (q.last_delay, q.max_recent_delay) == (2, 2)
    assert q.stats().stale_steps_dropped == 3


def test_outdated_chunks_are_rejected_and_counted_not_errors() -> None:
    q = ChunkQueue(HOLD)
    for _ in range(4):
        q.pop()
    q.push(stamped(3, 6, 1.0), 3)
    older = q.push(stamped(2, 6, 2.0), 2)
    assert (older.status, older.accepted, older.applied_steps) == ("rejected_older", False, 0)
    expired = q.push(stamped(3, 1, 3.0), 3)
    assert (expired.status, expired.stale_dropped) == ("rejected_expired", 1)
    np.testing.assert_array_equal(q.pop().action, [4.0, 1.0])
    s = q.stats()
    assert (s.chunks_accepted, s.chunks_rejected) == (1, 2)


def test_any_float32_layout_is_accepted() -> None:
    q = ChunkQueue(HOLD)
    fortran = np.asfortranarray(stamped(0, 4, 1.0))
    strided = stamped(0, 8, 2.0)[::2]
    q.push(fortran, 0)
    np.testing.assert_array_equal(q.leftover().actions, stamped(0, 4, 1.0))
    q.push(strided, np.int64(0))  # numpy integer stamps are ints too
    np.testing.assert_array_equal(q.leftover().actions, stamped(0, 8, 2.0)[::2])
    assert q.sample(np.float64(-0.5)).status == "tracking"


def test_outputs_are_copies() -> None:
    q = ChunkQueue(HOLD)
    chunk = stamped(0, 4, 1.0)
    q.push(chunk, 0)
    chunk[:] = 99.0  # the queue copied it on push
    left = q.leftover()
    left.actions[:] = -1.0
    q.hold_target[:] = -1.0
    np.testing.assert_array_equal(q.leftover().actions, stamped(0, 4, 1.0))
    np.testing.assert_array_equal(q.pop().action, [0.0, 1.0])


@pytest.mark.parametrize(
    ("chunk", "k_obs", "error"),
    [
        (stamped(2, 4, 9.0).astype(np.float64), 2, ArrayLayoutError),
        (stamped(2, 4, 9.0).tolist(), 2, ArrayLayoutError),
        (stamped(2, 4, 9.0).reshape(1, 4, 2), 2, ArrayLayoutError),
        (np.zeros((4, 3), np.float32), 2, ArrayLayoutError),
        (np.zeros((0, 2), np.float32), 2, QueueMisuseError),
        (np.where(np.eye(4, 2) > 0, np.nan, 1.0).astype(np.float32), 2, NonFiniteError),
        (np.full((4, 2), np.inf, np.float32), 2, NonFiniteError),
        (stamped(3, 4, 9.0), 3, QueueMisuseError),  # from the future: only steps < 2 observed
        (stamped(2, 4, 9.0), -1, QueueMisuseError),
        (stamped(2, 4, 9.0), 1.5, QueueMisuseError),
    ],
)
def test_misuse_is_a_typed_error_and_changes_nothing(
    chunk: object, k_obs: object, error: type[CueflowError]
) -> None:
    q = ChunkQueue(HOLD)
    q.push(stamped(0, 6, 1.0), 0)
    q.pop()
    q.pop()
    before = snapshot(q)
    with pytest.raises(error) as info:
        q.push(chunk, k_obs)  # type: ignore[arg-type]
    assert isinstance(info.value, CueflowError)
    assert snapshot(q) == before


def test_bad_hold_updates_are_typed_errors_and_change_nothing() -> None:
    q = ChunkQueue(HOLD)
    q.push(stamped(0, 6, 1.0), 0)
    before = snapshot(q)
    cases: list[tuple[Callable[[F32], None], object, type[CueflowError]]] = [
        (q.reset, np.zeros(3, np.float32), ArrayLayoutError),
        (q.set_hold, np.array([1.0, np.nan], np.float32), NonFiniteError),
        (q.set_hold, np.zeros(2, np.float64), ArrayLayoutError),
    ]
    for call, bad, error in cases:
        with pytest.raises(error):
            call(bad)  # type: ignore[arg-type]
    assert snapshot(q) == before


def test_replace_blend() -> None:
    q = ChunkQueue(HOLD, blend=BlendPolicy.replace())
    q.push(const(6, 10.0, 100.0), 0)
    r = q.push(const(4, 20.0, 200.0), 0)
    assert (r.applied_steps, r.blended_steps) == (4, 0)
    np.testing.assert_array_equal(q.leftover().actions, const(4, 20.0, 200.0))


def test_crossfade_blend() -> None:
    q = ChunkQueue(HOLD, blend=BlendPolicy.crossfade(3))
    q.push(const(6, 10.0, 100.0), 0)
    r = q.push(const(5, 20.0, 200.0), 0)
    # New-chunk weights 1/4, 2/4, 3/4, then 1.
    expected = [[12.5, 125.0], [15.0, 150.0], [17.5, 175.0], [20.0, 200.0], [20.0, 200.0]]
    np.testing.assert_allclose(q.leftover().actions, expected, rtol=1e-6)
    assert r.blended_steps == 3
    # Only 2 old steps left: the ramp compresses to 1/3, 2/3 and still ends on the new chunk.
    q2 = ChunkQueue(HOLD, blend=BlendPolicy.crossfade(3))
    q2.push(const(2, 0.0, 0.0), 0)
    q2.push(const(4, 3.0, 30.0), 0)
    np.testing.assert_allclose(
        q2.leftover().actions, [[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [3.0, 30.0]], rtol=1e-6
    )


def test_weighted_average_blend() -> None:
    q = ChunkQueue(HOLD, blend=BlendPolicy.weighted_average(0.3, 0.7))
    q.push(const(3, 10.0, 100.0), 0)
    r = q.push(const(5, 20.0, 200.0), 0)
    expected = [[17.0, 170.0]] * 3 + [[20.0, 200.0]] * 2
    np.testing.assert_allclose(q.leftover().actions, expected, rtol=1e-6)
    assert r.blended_steps == 3
    q.set_blend(BlendPolicy.replace())
    q.push(const(2, 1.0, 1.0), 0)
    np.testing.assert_array_equal(q.leftover().actions, const(2, 1.0, 1.0))


def test_sample_interpolates_and_consumes_each_step_once() -> None:
    q = ChunkQueue(HOLD)
    q.push(stamped(0, 4, 1.0), 0)
    s = q.sample(-0.5)  # halfway from the hold (t = -1) to action 0 (t = 0)
    assert (s.status, s.consumed, s.next_step) == ("tracking", 0, 0)
    np.testing.assert_allclose(s.target, [0.25, 0.25])
    s = q.sample(1.25)
    assert (s.consumed, s.next_step) == (2, 2)
    np.testing.assert_allclose(s.target, [1.25, 1.0])
    assert q.sample(1.75).consumed == 0
    s = q.sample(3.5)
    assert (s.status, s.consumed, s.underruns) == ("holding", 2, 0)
    np.testing.assert_array_equal(s.target, [3.0, 1.0])
    s = q.sample(6.0)
    assert (s.consumed, s.underruns, s.next_step) == (3, 3, 7)
    behind = q.sample(2.0)
    assert (behind.status, behind.consumed) == ("behind", 0)
    for bad in (math.nan, math.inf, -math.inf):
        s = q.sample(bad)
        assert (s.status, s.consumed) == ("invalid_time", 0)
        np.testing.assert_array_equal(s.target, [3.0, 1.0])
    assert q.stats().steps_consumed == 7
    assert q.stats().max_gap == 3
    assert s.target.dtype == np.float32


def test_sample_zero_order_hold() -> None:
    q = ChunkQueue(HOLD, interpolation="hold")
    q.push(stamped(0, 4, 1.0), 0)
    np.testing.assert_array_equal(q.sample(2.9).target, [2.0, 1.0])


def test_leftover_for_real_time_chunking() -> None:
    q = ChunkQueue(HOLD)
    empty = q.leftover(pad_to=3)
    assert (empty.start_step, empty.real_steps) == (0, 0)
    np.testing.assert_array_equal(empty.actions, np.tile(HOLD, (3, 1)))
    assert q.leftover().actions.shape == (0, 2)
    q.push(stamped(0, 5, 1.0), 0)
    q.pop()
    q.pop()
    q.pop()
    left = q.leftover()
    assert (left.start_step, left.real_steps) == (3, 2)
    np.testing.assert_array_equal(left.actions, [[3.0, 1.0], [4.0, 1.0]])
    padded = q.leftover(pad_to=4)
    assert padded.real_steps == 2
    np.testing.assert_array_equal(padded.actions, [[3, 1], [4, 1], [4, 1], [4, 1]])
    assert q.leftover(pad_to=1).actions.shape == (1, 2)


def test_flush_keeps_the_hold_and_refuses_chunks_observed_before_it() -> None:
    q = ChunkQueue(HOLD)
    q.push(stamped(0, 10, 1.0), 0)
    q.pop()
    q.pop()
    q.pop()
    assert q.flush() == 7
    assert q.buffered_steps == 0
    np.testing.assert_array_equal(q.hold_target, [2.0, 1.0])
    assert q.push(stamped(2, 10, 2.0), 2).status == "rejected_older"
    assert q.pop().status == "idle", "holding after a flush is intentional, not an underrun"
    assert q.push(stamped(4, 3, 3.0), 4).accepted
    np.testing.assert_array_equal(q.pop().action, [4.0, 3.0])
    s = q.stats()
    assert (s.underruns, s.idle_steps, s.flushed_steps) == (0, 1, 7)


def test_reset_and_set_hold() -> None:
    q = ChunkQueue(HOLD)
    q.push(stamped(0, 10, 1.0), 0)
    q.pop()
    q.reset(np.array([7.0, 8.0], np.float32))
    assert (q.next_step, q.buffered_steps, q.last_delay) == (1, 0, None)
    assert q.push(stamped(0, 10, 2.0), 0).status == "rejected_older"
    np.testing.assert_array_equal(q.pop().action, [7.0, 8.0])
    q.push(stamped(2, 4, 3.0), 2)
    q.set_hold(np.array([4.0, 4.0], np.float32))
    assert q.buffered_steps == 4
    np.testing.assert_allclose(q.sample(1.5).target, [3.0, 3.5])  # (4,4) -> (2,3), halfway
