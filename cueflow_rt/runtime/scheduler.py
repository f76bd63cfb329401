"""The client side of chunked inference, as one plain state object for every loop that feeds a
:class:`~cueflow_rt._rust.ChunkQueue` from a policy: the bridge's observation loop, the
end-to-end benchmark and the latency-aware evaluation.

:class:`ChunkScheduler` owns everything between "an observation is taken now" and "this reply
goes into the queue": stamping ``k_obs``, deciding when to ask (the execution horizon and the
in-flight limit), building the real-time-chunking fields of a request, and dropping replies that
were in flight across a flush. It has no thread and no clock: the driver tells it what happened,
one method per event, and reads plain status values back. Steps are the queue's step axis; a
driver on a wall clock turns them into a time with :meth:`ChunkScheduler.next_capture_time` and
its own action period, a lockstep driver asks :meth:`ChunkScheduler.due` at its step index.

The rules, and why (docs/queue.md, "One scheduler"):

* **Stamp.** ``k_obs`` is the leftover's ``start_step`` (the queue's ``next_step``), taken in the
  same call as the leftover, so leftover row ``i`` and new chunk row ``i`` are for one step.
* **When to ask.** Until a chunk is accepted (and after a refused one, a flush or a lost link)
  every action step. After an accepted chunk stamped ``k_obs``, at ``k_obs + s - d``: ``s`` is
  the execution horizon the policy was trained and evaluated with, ``d`` the queue's recent delay
  (at most ``s - 1``), so the next chunk lands as the arm reaches row ``s`` of this one, the row
  where synchronous evaluation would have observed again. At most ``max_in_flight`` requests are
  out at once; with one, the spacing is never below the delay. ``sync`` asks only once the plan
  has run out, keeps the first ``s`` rows of each chunk and stamps them with the step they
  arrive at (:meth:`ChunkScheduler.stamp`): the arm held still meanwhile, as openpi's
  ActionChunkBroker's robot waits, so none of them is stale.
* **Real-time chunking** (``rtc``, once something is planned): the leftover padded to the
  horizon with its last real action (a zero would decode to the dataset mean), ``real_steps``
  (how many rows are the plan; a server drops the rest), the delay ``d`` (the max of the queue's
  recent delays, counted in consumed steps, at most ``H // 2`` so that ``d <= s <= H - d`` has a
  solution) and the execution horizon ``s = H - real_steps``, clipped into
  ``[max(1, d), H - d]``. That is the paper's ``s``: the steps the plan's chunk has run since its
  observation, so its guidance ramp ends exactly where the real leftover ends and never pulls
  toward padding. It holds whatever the cadence (the bridge's ``s - d``, or one chunk a step).
  With ``rtc_method`` set (``guided`` or ``trained``) the request names how the server must
  honour it (``rtc/method``); unset, the server's declared ``rtc_mode`` applies.
* **Flush.** A flush (a stall, a pause, a reset) makes every reply then in flight void: the
  queue already refuses chunks stamped before it, but not one captured in the very step of the
  flush, which carries the same stamp as a fresh one; the scheduler's generation catches it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import ChunkQueue, CueflowError, PushResult

__all__ = [
    "Arrival",
    "ChunkScheduler",
    "Mode",
    "Request",
    "SchedulerConfig",
    "SchedulerError",
    "rtc_execution_horizon",
    "steady_spacing",
]


class SchedulerError(CueflowError):
    """A scheduler configured or driven in a way it cannot honour (a driver's bug)."""


class Mode(enum.Enum):
    SYNC = "sync"  # observe once the plan ran out; keep the first s rows
    ASYNC = "async"  # observe s - d steps after each accepted chunk's capture; the whole chunk
    RTC = "rtc"  # as async, each request carrying the plan it must continue


RTC_METHODS = ("guided", "trained")  # as the server's rtc/method reads them


class Arrival(enum.Enum):
    PUSH = "push"  # hand the chunk to the queue
    DISCARDED_STALE = "discarded_stale"  # captured before a flush: never queued


@dataclass(frozen=True)
class SchedulerConfig:
    horizon: int  # H: actions per chunk
    execution_horizon: int  # s: rows of each chunk the policy was evaluated executing
    mode: Mode = Mode.ASYNC
    max_in_flight: int = 1
    rtc_method: str | None = None  # "guided" or "trained" (RTC only); None: the server's

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise SchedulerError(f"the horizon must be at least 1, got {self.horizon}")
        if not 1 <= self.execution_horizon <= self.horizon:
            raise SchedulerError(f"the execution horizon must be in 1..{self.horizon}, "
                                 f"got {self.execution_horizon}")  # fmt: skip
        if self.max_in_flight < 1:
            raise SchedulerError(f"max_in_flight must be at least 1, got {self.max_in_flight}")
        if self.rtc_method is not None and (
            self.mode is not Mode.RTC or self.rtc_method not in RTC_METHODS
        ):
            raise SchedulerError(f"rtc_method is one of {RTC_METHODS} and needs the rtc mode, "
                                 f"got {self.rtc_method!r} in {self.mode.value}")  # fmt: skip


RequestField = npt.NDArray[np.float32] | np.int64 | str


@dataclass(frozen=True, eq=False)
class Request:
    """One observation's ticket: its stamp and the fields it carries besides the observation."""

    seq: int
    k_obs: int
    generation: int
    fields: dict[str, RequestField] = field(default_factory=dict)

    @property
    def rtc_delay(self) -> int:
        """The ``d`` this request asked for; -1 when it carries no real-time chunking."""
        value = self.fields.get("rtc/delay_steps")
        return -1 if value is None or isinstance(value, str) else int(value)


def rtc_execution_horizon(horizon: int, real_steps: int, delay: int) -> int:
    """``s = H - real_steps`` clipped into ``[max(1, d), H - d]`` (``d <= H // 2``)."""
    return min(max(horizon - real_steps, 1, delay), horizon - delay)


def steady_spacing(execution_horizon: int, delay: int) -> int:
    """Steps between captures with a constant delay ``d`` and one request in flight: ``s - d``
    (``d`` taken at most ``s - 1``), never below ``d`` (the reply must be in first)."""
    return max(execution_horizon - min(delay, execution_horizon - 1), delay)


class ChunkScheduler:
    """Plain state; one method per event. Not thread-safe: one driver thread calls it."""

    def __init__(self, config: SchedulerConfig) -> None:
        self.config = config
        self.generation = 0  # bumped by every flush and lost link
        self.next_capture_step = 0  # ask at once
        self.accepted = 0
        self._seq = 0
        self._in_flight: dict[int, Request] = {}
        self._skip_rtc = False

    @property
    def in_flight(self) -> int:
        return len(self._in_flight)

    # --- when to ask ------------------------------------------------------------------------

    def due(self, step: int, planned_steps: int) -> bool:
        """Whether to capture at ``step`` with ``planned_steps`` still planned (lockstep)."""
        if len(self._in_flight) >= self.config.max_in_flight:
            return False
        if self.config.mode is Mode.SYNC:
            return planned_steps == 0
        return step >= self.next_capture_step

    def steps_until_due(self, k_obs: int) -> int:
        """Steps after a capture stamped ``k_obs`` when the next one is due (<= 0: at once)."""
        return self.next_capture_step - k_obs

    def next_capture_time(self, t_capture: float, k_obs: int, period_s: float) -> float:
        """For a wall-clock driver: when to capture next after the capture stamped ``k_obs`` at
        ``t_capture`` was answered; never sooner than one action period after it, so a driver
        never asks faster than the action rate (the tick's steps follow the same clock)."""
        return t_capture + max(1, self.steps_until_due(k_obs)) * period_s

    # --- events -----------------------------------------------------------------------------

    def capture(self, queue: ChunkQueue) -> Request:
        """An observation is taken now: its stamp, and its real-time-chunking fields (``rtc``
        with something planned, unless :meth:`drop_rtc_leftover` asked for a fresh plan)."""
        if len(self._in_flight) >= self.config.max_in_flight:
            raise SchedulerError(f"{len(self._in_flight)} requests already in flight "
                                 f"(at most {self.config.max_in_flight})")  # fmt: skip
        h = self.config.horizon
        leftover = queue.leftover(pad_to=h)
        k_obs = int(leftover.start_step)
        fields: dict[str, RequestField] = {}
        if self.config.mode is Mode.RTC and self._skip_rtc:
            self._skip_rtc = False
        elif self.config.mode is Mode.RTC and leftover.real_steps > 0:
            real = int(leftover.real_steps)
            delay = min(queue.max_recent_delay or 0, h // 2)
            fields = {
                "rtc/leftover": np.ascontiguousarray(leftover.actions, dtype=np.float32),
                "rtc/real_steps": np.int64(real),
                "rtc/delay_steps": np.int64(delay),
                "rtc/execution_horizon": np.int64(rtc_execution_horizon(h, real, delay)),
            }
            if self.config.rtc_method is not None:
                fields["rtc/method"] = self.config.rtc_method
        request = Request(self._seq, k_obs, self.generation, fields)
        self._seq += 1
        self._in_flight[request.seq] = request
        self.next_capture_step = k_obs + 1  # unless a chunk is accepted: every action step
        return request

    def arrived(self, request: Request) -> Arrival:
        """The reply to ``request`` is in: push it, or drop it (captured before a flush)."""
        if self._in_flight.pop(request.seq, None) is None:
            return Arrival.DISCARDED_STALE  # given up on (a lost link): never queued
        if request.generation != self.generation:
            return Arrival.DISCARDED_STALE
        return Arrival.PUSH

    def stamp(self, request: Request, queue: ChunkQueue) -> int:
        """The step an arrived chunk's row 0 is for, as the queue is to be told: the capture's
        ``k_obs``, so the queue drops the rows for steps consumed meanwhile; in ``sync``, the
        queue's ``next_step`` now: the plan had run out, the arm held still while the chunk was
        computed, so its row 0 is still the next action (openpi's broker: the robot waits)."""
        return int(queue.next_step) if self.config.mode is Mode.SYNC else request.k_obs

    def rows(self, chunk: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """What of an arrived chunk goes into the queue: all of it; in ``sync``, the first s."""
        if self.config.mode is Mode.SYNC:
            return chunk[: self.config.execution_horizon]
        return chunk

    def pushed(
        self, request: Request, result: PushResult, queue: ChunkQueue, stamp: int | None = None
    ) -> None:
        """The queue took (or refused) the chunk pushed at ``stamp`` (what :meth:`stamp` gave;
        by default what it gives now): an accepted one sets the next capture."""
        if not result.accepted:
            return  # refused (older than the plan, or expired): ask again next step
        self.accepted += 1
        s = self.config.execution_horizon
        if self.config.mode is Mode.SYNC:
            # The s rows kept run out s steps after their stamp: observe then, as ``due`` does
            # in lockstep.
            start = self.stamp(request, queue) if stamp is None else stamp
            self.next_capture_step = max(self.next_capture_step, start + s)
            return
        delay = min(queue.max_recent_delay or 0, s - 1)
        self.next_capture_step = max(self.next_capture_step, request.k_obs + s - delay)

    def flush(self) -> None:
        """The plan was dropped (a stall, a pause, a reset): replies in flight are void, and the
        next observation may go out at once."""
        self.generation += 1
        self.next_capture_step = 0

    def link_lost(self) -> None:
        """The requests in flight will never be answered (the connection dropped)."""
        self._in_flight.clear()
        self.flush()

    def drop_rtc_leftover(self) -> None:
        """The next request carries no leftover: the policy plans afresh (after staging)."""
        self._skip_rtc = True
