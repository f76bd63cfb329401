"""One producer thread and one consumer thread through thousands of pushes and samples.

Every chunk says, in dimension 0 of each action, the step that action is meant for, and in
dimension 1 which push it came from. The consumer checks that it executes each step exactly once,
in order, with an action meant for that step. Timing is left to the scheduler (small sleeps vary
the arrival times); nothing asserts on wall-clock time.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from cueflow_rt._rust import BlendPolicy, ChunkQueue

PUSHES = 2000
HORIZON = 12


@dataclass
class Producer:
    queue: ChunkQueue
    seed: int
    statuses: Counter[str] = field(default_factory=Counter)
    error: BaseException | None = None

    def run(self) -> None:
        rng = random.Random(self.seed)
        try:
            for chunk_id in range(1, PUSHES + 1):
                # Stamp the observation as the runtime does: from next_step, or from the leftover
                # snapshot real-time chunking takes (both read the same step).
                queue = self.queue
                k_obs = queue.next_step if chunk_id % 2 else queue.leftover().start_step
                # "Inference": a varying delay during which the consumer keeps consuming steps.
                time.sleep(rng.choice((0.0, 0.0, 0.0002, 0.0005, 0.001)))
                horizon = rng.randint(1, HORIZON)
                steps = np.arange(k_obs, k_obs + horizon, dtype=np.float32)
                chunk = np.stack([steps, np.full(horizon, chunk_id, np.float32)], axis=1)
                self.statuses[self.queue.push(chunk, k_obs).status] += 1
        except BaseException as e:  # surfaced by the test thread
            self.error = e


def run_pair(producer: Producer, consume: Callable[[threading.Event], None]) -> None:
    """Run both threads; the consumer stops once the producer has made its last push."""
    done = threading.Event()
    producer_thread = threading.Thread(target=producer.run)
    consumer_thread = threading.Thread(target=consume, args=(done,))
    producer_thread.start()
    consumer_thread.start()
    producer_thread.join()
    done.set()
    consumer_thread.join()
    if producer.error is not None:
        raise producer.error


@pytest.mark.parametrize("blend", [BlendPolicy.replace(), BlendPolicy.crossfade(4)], ids=repr)
def test_pop_consumer_executes_every_step_once_in_order(blend: BlendPolicy) -> None:
    hold = np.array([-1.0, 0.0], np.float32)
    queue = ChunkQueue(hold, blend=blend)
    producer = Producer(queue, seed=7)
    popped: list[tuple[int, str, float, float]] = []

    def consume(done: threading.Event) -> None:
        while not done.is_set():
            p = queue.pop()
            popped.append((p.step, p.status, float(p.action[0]), float(p.action[1])))
            if len(popped) % 2 == 0:
                time.sleep(0.0001)

    run_pair(producer, consume)

    steps = [p[0] for p in popped]
    assert steps == list(range(len(popped))), "a step was lost, repeated or reordered"
    last_action = (float(hold[0]), float(hold[1]))
    last_id = 0.0
    for step, status, a0, a1 in popped:
        if status == "executed":
            # Blends mix actions meant for the same step, so dim 0 stays that step.
            assert a0 == pytest.approx(step, rel=1e-6, abs=1e-3), f"step {step} ran {a0}'s action"
            if blend == BlendPolicy.replace():
                assert a1 >= last_id, "an older chunk's action ran after a newer one's"
                last_id = a1
            last_action = (a0, a1)
        else:
            assert (a0, a1) == last_action, "the hold is not the last executed action"

    stats = queue.stats()
    by_status = Counter(p[1] for p in popped)
    assert stats.steps_consumed == len(popped)
    assert stats.steps_executed == by_status["executed"]
    assert stats.underruns == by_status["underrun"]
    assert stats.idle_steps == by_status["idle"]
    assert stats.chunks_accepted == producer.statuses["accepted"]
    assert stats.chunks_rejected == PUSHES - producer.statuses["accepted"]
    assert stats.chunks_accepted > 0 and stats.steps_executed > 0


def test_sample_consumer_moves_forward_only() -> None:
    queue = ChunkQueue(np.array([-1.0, 0.0], np.float32))  # the hold stands for "step -1"
    producer = Producer(queue, seed=11)
    seen: dict[str, int] = {"samples": 0, "consumed": 0}
    failures: list[str] = []

    def consume(done: threading.Event) -> None:
        rng = random.Random(3)
        t = -1.0
        last_next = queue.next_step
        last_target = -1.0
        while not done.is_set():
            t += rng.choice((0.0, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5))
            s = queue.sample(t)
            seen["samples"] += 1
            seen["consumed"] += s.consumed
            target = float(s.target[0])
            if s.next_step != max(last_next, int(np.floor(t)) + 1):
                failures.append(f"t={t}: next_step {s.next_step} after {last_next}")
            if s.consumed != s.next_step - last_next:
                failures.append(f"t={t}: consumed {s.consumed} != {s.next_step - last_next}")
            # Each action says which step it is for, so the target is never ahead of time and,
            # with Replace, never goes back to an earlier step.
            eps = 1e-3 + 1e-6 * abs(t)  # float32 targets: allow a few ulps at large steps
            if target > t + eps or target < last_target - eps:
                failures.append(f"t={t}: target {target} after {last_target}")
            last_next, last_target = s.next_step, target
            if seen["samples"] % 8 == 0:
                time.sleep(0.0001)

    run_pair(producer, consume)

    assert not failures, failures[:5]
    stats = queue.stats()
    assert stats.steps_consumed == seen["consumed"] == queue.next_step
    assert stats.steps_executed + stats.underruns + stats.idle_steps == stats.steps_consumed
    assert stats.chunks_accepted + stats.chunks_rejected == PUSHES
    assert stats.chunks_accepted > 0 and stats.steps_executed > 0
