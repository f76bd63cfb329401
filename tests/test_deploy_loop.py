"""The observation loop, driven step by step with a fake clock, link, cameras and judge over a
real chunk queue: what each observation carries, the consumed-step bookkeeping, refusals, link
loss and bounded reconnection, the stall guard, and the end of a task."""

from __future__ import annotations

import math

import numpy as np
import pytest
from deploy_fakes import HORIZON, REST, Harness, harness

from cueflow_rt.bridge.errors import (
    LinkLostError,
    ServerRefusedError,
    TaskRefusedError,
)
from cueflow_rt.bridge.observation_loop import LoopConfig, Phase
from cueflow_rt.bridge.policy_link import Backoff
from cueflow_rt.runtime.scheduler import Mode


def phase(h: Harness) -> Phase:
    return h.loop.phase  # a call: the type checker keeps no earlier narrowing


def test_first_observation_grounds_then_observations_follow_the_action_rate() -> None:
    h = harness()
    wake = h.loop.update()
    first = h.link.requests[0]
    assert first["prompt"] == "Give me the bag with order number 2" and first["task/id"] == "t1"
    assert first["task/first_frame"].shape == (24, 32, 3)
    assert first["observation/images"].shape == (2, 16, 16, 3)
    assert first["observation/state"].dtype == np.float32
    assert phase(h) is Phase.RUNNING
    assert h.loop.grounding == {"status": "ready", "prompt": "p", "label": "bag_order_2"}
    assert h.loop.cue is not None and h.loop.cue.shape == (4, 4)
    assert wake == pytest.approx(100.0 + 1 / 15)
    h.clock.t = wake - 0.001  # not yet due: nothing is sent
    assert h.loop.update() == pytest.approx(wake)
    assert len(h.link.requests) == 1
    h.clock.t = wake
    h.loop.update()
    second = h.link.requests[1]
    assert "task/first_frame" not in second  # grounded once per task
    assert second["prompt"] == first["prompt"] and second["task/id"] == "t1"
    np.testing.assert_array_equal(h.loop.first_frame, first["task/first_frame"])


def test_replies_are_stamped_with_the_step_of_their_observation() -> None:
    h = harness()
    h.loop.update()
    h.arm.consume(3)
    k_capture = h.arm.queue.next_step
    h.link.during = lambda: h.arm.consume(2)  # two steps run while the request is out
    h.clock.t += 1 / 15
    h.loop.update()
    k_obs, chunk, result = h.arm.pushes[-1]
    assert k_obs == k_capture
    assert result.accepted and result.delay_steps == 2 and result.stale_dropped == 2
    # The action the policy meant for step k_obs + 2 is the one planned for that step.
    plan = h.arm.queue.leftover()
    assert plan.start_step == k_capture + 2
    np.testing.assert_array_equal(plan.actions[0], chunk[2])
    ex = h.loop.stats.exchanges[-1]
    assert ex.status == "accepted" and ex.delay_steps == 2 and ex.server_infer_ms == 5.0
    # A reply that arrives after its whole horizon ran is refused by the queue, never executed.
    h.link.during = lambda: h.arm.consume(HORIZON + 1)
    before = h.arm.queue.leftover().actions.copy()
    h.clock.t += 1 / 15
    h.loop.update()
    assert h.loop.stats.exchanges[-1].status == "rejected_expired"
    assert h.arm.queue.stats().chunks_rejected == 1
    assert before.shape[0] >= 0


def test_the_loop_executes_s_steps_of_each_chunk_before_asking_again() -> None:
    h = harness(execution_horizon=4)
    wake = h.loop.update()  # accepted at once (no step ran while it was out)
    assert wake == pytest.approx(100.0 + 4 / 15) and len(h.link.requests) == 1
    assert h.arm.next_dues == [pytest.approx(wake)]  # the arm's command timeout counts from it
    for n in range(1, 4):  # three action steps pass: nothing is sent, the guard does not brake
        h.clock.t = 100.0 + n / 15
        h.arm.consume(1)
        assert h.loop.update() == pytest.approx(wake)
        assert h.guard.update(h.clock.t) is False
    assert len(h.link.requests) == 1 and h.arm.holds == []
    # Two steps run while the next request is out: the one after it goes out two steps sooner,
    # so that its chunk lands as the arm reaches the fourth step of this one.
    h.clock.t = wake
    h.link.during = lambda: h.arm.consume(2)
    again = h.loop.update()
    assert len(h.link.requests) == 2 and h.loop.stats.exchanges[-1].delay_steps == 2
    assert again == pytest.approx(wake + (4 - 2) / 15)
    assert h.arm.next_dues[-1] == pytest.approx(wake + 4 / 15)  # due s steps after its capture


def test_a_reply_late_past_the_planned_gap_is_a_stall() -> None:
    h = harness(execution_horizon=4)
    due = h.loop.update()
    assert h.guard.update(due + 0.19) is False  # the planned gap plus the guard's window
    assert h.guard.update(due + 0.21) is True and h.arm.holds == [True]
    assert h.arm.queue.buffered_steps == 0  # flushed: the old plan is never resumed


def test_rtc_inputs_are_the_leftover_and_the_recent_delay() -> None:
    h = harness(chunking="rtc")
    h.link.during = lambda: h.arm.consume(2)
    h.loop.update()
    h.clock.t += 1 / 15
    h.arm.consume(1)
    expected = h.arm.queue.leftover(pad_to=HORIZON)
    h.loop.update()
    obs = h.link.requests[-1]
    np.testing.assert_array_equal(obs["rtc/leftover"], expected.actions)
    assert obs["rtc/leftover"].shape == (HORIZON, 7)
    assert int(obs["rtc/real_steps"]) == expected.real_steps
    assert int(obs["rtc/delay_steps"]) == 2
    # s: the steps the plan's chunk has run since its observation (3 = H - real_steps), so the
    # guidance ramp ends where the real leftover ends.
    assert int(obs["rtc/execution_horizon"]) == 3 == HORIZON - expected.real_steps


@pytest.mark.parametrize(
    ("offered", "carries_rtc", "mode"),
    [(("guided", "trained"), True, Mode.RTC), (("guided",), False, Mode.SYNC)],
)
def test_auto_chunking_takes_training_time_rtc_only_where_the_server_offers_it(
    offered: tuple[str, ...], carries_rtc: bool, mode: Mode
) -> None:
    h = harness(chunking="auto", rtc_modes=offered)
    assert h.loop.scheduler.config.mode is mode  # else sync: it held its success under delay
    h.loop.update()
    h.clock.t += 1 / 15
    h.arm.consume(1)
    h.loop.update()
    obs = h.link.requests[-1]
    assert ("rtc/leftover" in obs) is carries_rtc
    assert obs.get("rtc/method") == ("trained" if carries_rtc else None)


def test_sync_chunking_executes_s_rows_and_observes_when_they_run_out() -> None:
    h = harness(chunking="sync", execution_horizon=4)
    wake = h.loop.update()
    assert h.arm.queue.buffered_steps == 4  # the first s rows of the chunk, not all H
    assert wake == pytest.approx(100.0 + 4 / 15)
    h.clock.t = wake
    h.arm.consume(4)  # the plan ran out
    h.link.during = lambda: h.arm.consume(2)  # the arm holds for 2 steps of round trip
    again = h.loop.update()
    # Stamped at arrival: the arm held still, so no row is stale and all s of them run.
    assert h.loop.stats.exchanges[-1].delay_steps == 0 and h.arm.queue.buffered_steps == 4
    assert again == pytest.approx(wake + (2 + 4) / 15)  # when those rows end, never s - d
    assert "rtc/leftover" not in h.link.requests[-1]


def test_an_ungrounded_instruction_moves_nothing() -> None:
    h = harness()
    h.link.ground = {"status": "not_found", "reason": "no bag with order number 2"}
    with pytest.raises(TaskRefusedError, match="not_found: no bag with order number 2"):
        h.loop.update()
    assert phase(h) is Phase.FAILED and not h.arm.pushes
    assert h.loop.update() == math.inf  # finished: nothing more happens


def test_a_malformed_reply_is_a_typed_error() -> None:
    h = harness()
    h.link.chunk_for = lambda obs: np.zeros((HORIZON, 6), np.float32)  # type: ignore[method-assign]
    with pytest.raises(ServerRefusedError, match="malformed"):
        h.loop.update()
    assert not h.arm.pushes


def test_a_non_finite_chunk_never_reaches_the_plan() -> None:
    h = harness()
    h.loop.update()
    h.link.chunk_for = lambda obs: np.full((HORIZON, 7), np.nan, np.float32)  # type: ignore[method-assign]
    h.clock.t += 1 / 15
    h.loop.update()
    assert h.loop.stats.exchanges[-1].status == "rejected_invalid"
    assert np.isfinite(h.arm.queue.leftover().actions).all()


def test_backoff_is_exponential_capped_and_bounded() -> None:
    b = Backoff(initial_s=0.1, factor=2.0, max_delay_s=0.5, max_attempts=5)
    delays = [b.next_delay() for _ in range(6)]
    assert delays == [0.1, 0.2, 0.4, 0.5, 0.5, None]
    assert b.budget_s == pytest.approx(1.7)
    b.reset()
    assert b.next_delay() == 0.1
    with pytest.raises(ValueError):
        Backoff(initial_s=0.0)
    with pytest.raises(ValueError):
        Backoff(max_attempts=0)


def test_link_loss_reconnects_with_bounded_backoff_and_regrounds() -> None:
    h = harness()
    h.loop.update()
    frame = h.loop.first_frame
    h.link.fail = True
    h.clock.t += 1 / 15
    wake = h.loop.update()
    assert phase(h) is Phase.RECONNECTING and wake == pytest.approx(h.clock.t + 0.1)
    h.link.fail, h.link.reconnect_fail = False, True
    attempts_at = []
    for _ in range(3):  # refused twice more, spaced 0.2 then 0.4 s
        h.clock.t = wake
        before = h.link.reconnects
        wake = h.loop.update()
        assert h.link.reconnects == before + 1
        attempts_at.append(round(wake - h.clock.t, 6))
    assert attempts_at == [0.2, 0.4, 0.4]  # capped at max_delay_s
    h.clock.t = wake - 0.01  # not due: no attempt
    before = h.link.reconnects
    h.loop.update()
    assert h.link.reconnects == before
    h.link.reconnect_fail = False
    h.clock.t = wake
    h.loop.update()  # reconnected; the next update observes
    assert phase(h) is Phase.RUNNING and h.loop.stats.reconnects == 1
    h.loop.update()
    resent = h.link.requests[-1]
    np.testing.assert_array_equal(resent["task/first_frame"], frame)  # the task's own frame


def test_link_loss_past_every_attempt_is_a_typed_error() -> None:
    h = harness(backoff=Backoff(initial_s=0.1, max_delay_s=0.1, max_attempts=3))
    h.loop.update()
    h.link.fail = h.link.reconnect_fail = True
    h.clock.t += 1 / 15
    wake = h.loop.update()
    with pytest.raises(LinkLostError, match="3 reconnection attempts"):
        for _ in range(10):
            h.clock.t = wake
            wake = h.loop.update()
    assert phase(h) is Phase.FAILED and h.link.reconnects == 3


def test_stall_guard_holds_flushes_and_drops_replies_from_before_the_stall() -> None:
    h = harness()
    h.loop.update()  # a chunk is accepted: the guard is armed
    t_fresh = h.clock.t
    assert h.guard.update(t_fresh + 0.19) is False and h.arm.holds == []
    planned = h.arm.queue.buffered_steps
    assert planned > 0
    # The next request (due one action step later) is out when the stall timeout passes: the
    # tick's guard holds the arm, flushes the queue, and the reply, captured before the flush, is
    # dropped on arrival.
    due = t_fresh - 0.01 + 1 / 15  # the fake link's reply takes 10 ms
    assert h.guard.update(due + 0.19) is False
    h.link.during = lambda: h.guard.update(due + 0.21)
    h.clock.t += 1 / 15
    h.loop.update()
    assert h.arm.holds == [True] and h.guard.stalls == 1 and h.guard.flushed_steps == planned
    assert h.arm.queue.buffered_steps == 0
    assert h.loop.stats.exchanges[-1].status == "discarded_stale"
    assert len(h.arm.pushes) == 1  # the stale chunk never reached the queue
    h.link.during = None
    h.clock.t += 1 / 15
    h.loop.update()  # a fresh observation: accepted, and the next tick lets the arm go again
    assert h.loop.stats.exchanges[-1].status == "accepted"
    assert h.guard.update(h.clock.t) is False and h.arm.holds == [True, False]


def test_success_sends_the_done_signal_and_returns_to_the_waiting_pose() -> None:
    h = harness()
    h.loop.update()
    for _ in range(3):
        h.clock.t += 1 / 15
        h.arm.consume(1)
        h.loop.update()
    h.judge.outcome = "success"
    h.clock.t += 1 / 15
    asked = len(h.link.requests)
    h.loop.update()
    assert h.loop.outcome == "success" and phase(h) is Phase.RETURNING
    done = h.link.requests[-1]
    assert done["task/done"] is True and "task/first_frame" not in done
    assert len(h.link.requests) == asked + 1 and h.loop.stats.done_sent
    _, path, result = h.arm.pushes[-1]
    assert result.accepted and path.shape == (5, 7)
    np.testing.assert_array_equal(path[-1, :6], REST[:6])
    assert np.all(path[:, 6] == path[0, 6])  # the gripper neither closes nor opens
    for _ in range(12):  # the return plays out; the policy is never asked again
        h.clock.t += 1 / 15
        h.arm.consume(1)
        h.states.value = np.asarray(h.arm.queue.hold_target, np.float32)
        h.loop.update()
        if h.loop.finished:
            break
    assert phase(h) is Phase.DONE
    assert len(h.link.requests) == asked + 1
    final = h.states.state()
    assert final is not None
    np.testing.assert_allclose(final[:6], REST[:6], atol=1e-6)


def test_the_time_limit_ends_the_task_even_while_reconnecting() -> None:
    h = harness(time_limit=1.0)
    h.loop.update()
    h.link.fail = h.link.reconnect_fail = True
    h.clock.t += 1 / 15
    h.loop.update()
    assert phase(h) is Phase.RECONNECTING
    h.clock.t += 1.0
    h.loop.update()
    assert h.loop.outcome == "time_limit" and phase(h) is Phase.RETURNING
    assert not h.loop.stats.done_sent  # no link: the return does not need one


def test_pause_stops_observations_and_reground_sends_a_new_frame() -> None:
    h = harness()
    paused = {"on": False}
    h.loop._pause = lambda: paused["on"]
    h.loop.update()
    paused["on"] = True
    h.clock.t += 1 / 15
    h.loop.update()
    assert len(h.link.requests) == 1
    paused["on"] = False
    h.loop.reground()
    h.clock.t += 1 / 15
    h.loop.update()
    obs = h.link.requests[-1]
    assert "task/first_frame" in obs
    assert not np.array_equal(obs["task/first_frame"], h.link.requests[0]["task/first_frame"])


def test_loop_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="action_hz"):
        LoopConfig("x", "t", action_hz=0.0)
    with pytest.raises(ValueError, match="task_id"):
        LoopConfig("x", "")
    with pytest.raises(ValueError, match="chunking"):
        LoopConfig("x", "t", chunking="fast")
    with pytest.raises(ValueError, match="real-time"):
        LoopConfig("x", "t", chunking="sync", rtc_method="trained")


def test_staging_pause_drops_the_reply_in_flight_and_resume_regrounds() -> None:
    h = harness(chunking="rtc")
    h.loop.update()
    h.link.during = h.loop.pause_inference  # the grasp is detected while a request is out
    h.clock.t += 1 / 15
    h.loop.update()
    assert h.loop.stats.exchanges[-1].status == "discarded_stale"
    assert len(h.arm.pushes) == 1
    h.link.during = None
    h.clock.t += 1 / 15
    h.loop.update()  # paused: nothing sent
    assert len(h.link.requests) == 2
    h.loop.drop_rtc_leftover()
    h.loop.request_reground()
    h.loop.resume_inference()
    h.clock.t += 1 / 15
    h.loop.update()
    obs = h.link.requests[-1]
    assert "task/first_frame" in obs and "rtc/leftover" not in obs
    assert h.loop.stats.exchanges[-1].status == "accepted"
