"""Benchmark: the action-chunk queue's per-call cost from Python.

``python -m cueflow_rt.bench.queue``.

Each figure includes what a Python caller pays: argument conversion, the numpy copy of the chunk,
releasing the GIL, taking the queue's lock and building the result object. ``push`` lands on a
full overlap (the most work a merge does); ``sample`` and ``pop`` run against a plan long enough
never to run dry, so they measure the tracking path. The last rows time single ``sample`` calls
while another thread pushes a chunk every millisecond (15x the policy rate), the situation of the
200 Hz tick beside the inference thread: lock contention and GIL hand-offs show up there.
"""

from __future__ import annotations

import argparse
import threading
import time
import timeit
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from cueflow_rt._rust import BlendPolicy, ChunkQueue

SIZES = [(50, 7), (50, 32), (16, 7)]
TICK = 15.0 / 200.0  # action steps per 200 Hz tick at a 15 Hz action rate


def per_call_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    """Best-of-`repeat` microseconds per call."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def pusher(q: ChunkQueue, chunk: np.ndarray) -> Callable[[], object]:
    return lambda: q.push(chunk, 0)  # same stamp each time: always a full overlap


def ticker(q: ChunkQueue) -> Callable[[], object]:
    clock = [0.0]

    def tick() -> object:
        clock[0] += TICK
        return q.sample(clock[0])

    return tick


def leftover_of(q: ChunkQueue, horizon: int) -> Callable[[], object]:
    return lambda: q.leftover(pad_to=horizon)


def uncontended(number: int, repeat: int) -> list[tuple[str, float]]:
    rows: list[tuple[str, float]] = []
    rng = np.random.default_rng(0)
    for horizon, dim in SIZES:
        chunk = rng.standard_normal((horizon, dim)).astype(np.float32)
        hold = np.zeros(dim, np.float32)
        for name, blend in (
            ("replace", BlendPolicy.replace()),
            ("crossfade(5)", BlendPolicy.crossfade(5)),
        ):
            q = ChunkQueue(hold, blend=blend)
            us = per_call_us(pusher(q, chunk), number, repeat)
            rows.append((f"push {name} H={horizon} D={dim}", us))
        # A plan that outlasts every timed call (number * repeat steps at most).
        long_plan = np.tile(chunk[:1], (number * repeat + 2, 1))
        q = ChunkQueue(hold)
        q.push(long_plan, 0)
        rows.append((f"sample D={dim}", per_call_us(ticker(q), number, repeat)))
        q = ChunkQueue(hold)
        q.push(long_plan, 0)
        rows.append((f"pop D={dim}", per_call_us(q.pop, number, repeat)))
        q = ChunkQueue(hold)
        q.push(chunk, 0)
        us = per_call_us(leftover_of(q, horizon), number, repeat)
        rows.append((f"leftover(pad_to={horizon}) D={dim}", us))
    return rows


@dataclass(frozen=True)
class ContendedLatency:
    """Per-call sample latency under a pushing producer, µs."""

    p50: float
    p99: float
    max: float


def contended(samples: int) -> ContendedLatency:
    """Per-call sample latency while a producer thread pushes (50, 7) chunks every 1 ms."""
    horizon, dim = 50, 7
    q = ChunkQueue(np.zeros(dim, np.float32))
    chunk = np.random.default_rng(1).standard_normal((horizon, dim)).astype(np.float32)
    stop = threading.Event()

    def produce() -> None:
        while not stop.is_set():
            q.push(chunk, q.next_step)
            time.sleep(0.001)

    producer = threading.Thread(target=produce)
    producer.start()
    try:
        durations = np.empty(samples)
        t = 0.0
        for i in range(samples):
            t += TICK
            start = time.perf_counter_ns()
            q.sample(t)
            durations[i] = (time.perf_counter_ns() - start) / 1e3
            if i % 64 == 0:
                time.sleep(0.0002)  # let the producer run, as a paced tick would
    finally:
        stop.set()
        producer.join()
    p50, p99 = np.percentile(durations, [50, 99])
    return ContendedLatency(float(p50), float(p99), float(durations.max()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow bench queue", description=__doc__)
    parser.add_argument("--number", type=int, default=2000, help="calls per timing sample")
    parser.add_argument("--repeat", type=int, default=7, help="timing samples (best is kept)")
    parser.add_argument(
        "--contended-samples", type=int, default=20000, help="sample calls timed under contention"
    )
    args = parser.parse_args(argv)
    lines = ["| call | µs per call |", "|---|---:|"]
    lines += [f"| {name} | {us:.2f} |" for name, us in uncontended(args.number, args.repeat)]
    c = contended(args.contended_samples)
    lines += [
        f"| sample D=7, producer pushing every 1 ms: {k} | {v:.2f} |" for k, v in asdict(c).items()
    ]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
