"""The bridge's side of the policy link: bounded reconnection, and the stall guard of the tick.

:class:`Backoff` spaces reconnection attempts exponentially up to a cap and gives up after a
bounded number of them. :class:`StallGuard` runs inside the 200 Hz tick: when no fresh chunk has
been accepted for ``stall_timeout_s`` past the time the next one was due (shorter than the
profile's command timeout, which stays the arm bridge's own backstop) it asks the arm bridge to
brake and hold, and flushes the chunk queue, so a chunk computed before the stall (from a pose
the arm has left while braking) can never be applied afterwards: the queue refuses observations stamped before a flush, and the guard's
``epoch`` lets the observation loop drop replies captured before it in the same action step.
The hold is released by the first chunk accepted after it, which the smoother joins without a jump.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy.typing as npt

from cueflow_rt._rust import ChunkQueue, PushResult

__all__ = ["DEFAULT_STALL_TIMEOUT_S", "ArmPort", "Backoff", "PolicyLink", "StallGuard"]

# No fresh chunk for this long: the guard brakes. Three missed 15 Hz chunks, not jitter. The
# profile's command timeout must cover it plus a stop from full speed (tests/test_stop_time.py).
DEFAULT_STALL_TIMEOUT_S = 0.2


class PolicyLink(Protocol):
    """The policy server as the bridge uses it (:class:`ClientLink` over ``PolicyClient``)."""

    @property
    def metadata(self) -> dict[str, Any]: ...

    def infer(self, obs: dict[str, Any], timeout_s: float) -> dict[str, Any]: ...

    def reconnect(self) -> None: ...

    def close(self) -> None: ...


class ArmPort(Protocol):
    """The arm side as the observation loop and the guard use it (an ``ArmBridge``)."""

    @property
    def queue(self) -> ChunkQueue | None: ...

    def push_chunk(
        self, chunk: npt.ArrayLike, k_obs: int, *, next_due: float | None = None
    ) -> PushResult: ...

    def request_hold(self, hold: bool = True) -> None: ...


@dataclass
class Backoff:
    """Delays before reconnection attempts: ``initial_s * factor**n`` capped at ``max_delay_s``;
    ``next_delay`` returns None once ``max_attempts`` delays have been handed out."""

    initial_s: float = 0.1
    factor: float = 2.0
    max_delay_s: float = 2.0
    max_attempts: int = 8
    attempts: int = 0

    def __post_init__(self) -> None:
        if self.initial_s <= 0 or self.factor < 1 or self.max_delay_s < self.initial_s:
            raise ValueError("Backoff needs 0 < initial_s <= max_delay_s and factor >= 1")
        if self.max_attempts < 1:
            raise ValueError("Backoff needs at least one attempt")

    def next_delay(self) -> float | None:
        if self.attempts >= self.max_attempts:
            return None
        delay = min(self.initial_s * self.factor**self.attempts, self.max_delay_s)
        self.attempts += 1
        return delay

    def reset(self) -> None:
        self.attempts = 0

    @property
    def budget_s(self) -> float:
        """The longest the whole sequence of delays can take."""
        return sum(
            min(self.initial_s * self.factor**n, self.max_delay_s) for n in range(self.max_attempts)
        )


class StallGuard:
    """Called by the tick thread (``update``) and by the observation loop (``fresh``)."""

    def __init__(self, arm: ArmPort, stall_timeout_s: float, now: float) -> None:
        if stall_timeout_s <= 0:
            raise ValueError("stall_timeout_s must be positive")
        self.arm = arm
        self.stall_timeout_s = stall_timeout_s
        self._lock = threading.Lock()
        self._fresh_until = now  # the next chunk is due then; a stall is stall_timeout_s later
        self._armed = False  # only after the first accepted chunk: before it the arm holds anyway
        self.holding = False
        self.epoch = 0  # incremented at every stall flush
        self.stalls = 0
        self.flushed_steps = 0

    def fresh(self, now: float, next_due: float | None = None) -> None:
        """A chunk was accepted by the queue; the next one is due at ``next_due`` (default: now,
        as for a client that asks every action step). A loop that executes ``s`` steps of each
        chunk passes the time its next chunk is due, so the planned gap is no stall."""
        with self._lock:
            self._fresh_until = now if next_due is None else max(now, next_due)
            self._armed = True

    def update(self, now: float) -> bool:
        """One tick: start or end a stall hold; returns whether the arm is held for a stall."""
        with self._lock:
            stale = now - self._fresh_until > self.stall_timeout_s
            if self._armed and stale and not self.holding:
                self.holding = True
                self.stalls += 1
                self.epoch += 1
                self.arm.request_hold(True)
                queue = self.arm.queue
                if queue is not None:
                    self.flushed_steps += queue.flush()
            elif self.holding and not stale:
                self.holding = False
                self.arm.request_hold(False)
            return self.holding
