"""The observation loop: one task from the first observation to the arm back at its waiting pose.

Plain state, one :meth:`ObservationLoop.update` per call, reading time from an injected clock and
never sleeping: a thread calls it (``runner``), tests drive it step by step with a fake clock.

It captures the cameras and the measured state and asks the server; the reply's chunk goes
into the queue. What is stamped, when the next observation goes out, what real-time chunking
gets and which replies are dropped is decided by the one
:class:`~cueflow_rt.runtime.scheduler.ChunkScheduler` every loop shares: the stamp is the queue's
``next_step`` (``k_obs``), so the queue drops the actions for steps consumed while the request was
out; after an accepted chunk the next observation goes out ``s - d`` action steps after its
capture (``s`` the execution horizon the checkpoint was trained and evaluated with, from the
server's action spec unless ``LoopConfig`` overrides it; ``d`` the queue's recent delay), so the
arm executes the rows of each chunk up to row ``s``, as in the evaluation, rather than the first
one or two of a fresh sample every step (which a chunked policy was never trained for, and which
lets consecutive samples disagree). Until a chunk is accepted (and after a refused one) it asks
every action step (the profile's 15 Hz). The first observation of a task carries the raw
instruction and the third-person camera's full frame, as the server's protocol wants
(docs/runtime.md); System 2 grounds it once. ``LoopConfig.chunking`` picks the scheduler's mode
against the server's contract (``server_check.chunking_for``; ``auto`` takes training-time
real-time chunking where the server offers it, else sync); with real-time chunking, every
observation also carries the scheduler's real-time-chunking fields once there is a plan.

Faults of the link: a reply later than ``request_timeout_s`` or a dropped connection makes the
loop reconnect with bounded backoff (:class:`~cueflow_rt.bridge.policy_link.Backoff`);
meanwhile the tick's :class:`~cueflow_rt.bridge.policy_link.StallGuard` has the arm brake and
hold. Out of attempts, the loop fails with :class:`LinkLostError`. After a reconnection the task's original first frame
is sent again, so a restarted server grounds the same cue.

Task end: the judge's decision (the simulator's rules on the embedded default; none on a real
arm) or the episode time limit. The loop then sends the done signal (``task/done``: the server
switches to the zero cue; that reply's chunk is never executed), plans the limit-checked return to
the waiting pose (:func:`~cueflow_rt.bridge.motion.plan_return`), feeds it to the queue one
action step at a time, and is done when the measured joints are back. No observation is sent
after the done signal, so the policy cannot reach for a bag again; the return keeps the gripper's
opening, so it cannot close on one.

Staging hook: the loop is the staging sequencer's ``InferenceControl``
(``pause_inference``, ``resume_inference``, ``drop_rtc_leftover``, ``request_reground``): paused,
it sends no observations and drops a reply that was in flight; ``pause`` (a callable) also stops
observations while it returns True. Either way the stall guard holds the arm unless something
else (the staging motion) keeps the queue fresh. ``watch`` (a callable) runs at every update
until the task ends and may raise the typed error that ends it (staging that cannot go on,
:mod:`cueflow_rt.bridge.staging.driver`).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.bridge.cameras import CameraRig, Capture
from cueflow_rt.bridge.errors import (
    CameraError,
    LinkLostError,
    ReturnMotionError,
    ServerRefusedError,
    TaskRefusedError,
)
from cueflow_rt.bridge.policy_link import ArmPort, Backoff, PolicyLink, StallGuard
from cueflow_rt.bridge.server_check import CHUNKING, ServerContract, chunking_for
from cueflow_rt.runtime.client import LinkError, ServerError
from cueflow_rt.runtime.scheduler import (
    Arrival,
    ChunkScheduler,
    Request,
    SchedulerConfig,
)

__all__ = [
    "Exchange",
    "LoopConfig",
    "ObservationLoop",
    "Phase",
    "StateSource",
    "TaskJudge",
    "execution_horizon",
]

F32 = npt.NDArray[np.float32]
N_DIM = 7


class Phase(enum.Enum):
    STARTING = "starting"  # no chunk accepted yet (grounding, first inference)
    RUNNING = "running"
    RECONNECTING = "reconnecting"
    RETURNING = "returning"  # task over: the scripted return to the waiting pose
    DONE = "done"
    FAILED = "failed"


class TaskJudge(Protocol):
    def judge(self, elapsed_s: float) -> str | None:
        """None while the task runs; otherwise the outcome's name ("success", ...)."""
        ...


class StateSource(Protocol):
    def state(self) -> F32 | None:
        """(7,) the newest measured joints (rad) and gripper opening (m), or None."""
        ...


@dataclass(frozen=True)
class LoopConfig:
    instruction: str
    task_id: str
    action_hz: float = 15.0
    request_timeout_s: float = 0.5  # a later reply is a stall: reconnect
    first_request_timeout_s: float = 20.0  # grounding and a cold policy
    episode_time_limit_s: float = 60.0
    chunking: str = "auto"  # sync, async, rtc, or auto: server_check.chunking_for
    rtc_method: str | None = None  # "guided" or "trained" (implies rtc); None: the server's
    execution_horizon: int | None = None  # s; None: the server's (its checkpoint's) value
    arrive_tolerance_rad: float = 0.03
    settle_timeout_s: float = 3.0  # after the return path ends
    done_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("action_hz", "request_timeout_s", "first_request_timeout_s",
                     "episode_time_limit_s", "arrive_tolerance_rad", "settle_timeout_s",
                     "done_timeout_s"):  # fmt: skip
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"LoopConfig.{name} must be positive and finite, got {value}")
        if not self.task_id:
            raise ValueError("LoopConfig.task_id must not be empty")
        if self.chunking not in CHUNKING:
            raise ValueError(f"LoopConfig.chunking is one of {CHUNKING}, got {self.chunking!r}")
        if self.rtc_method is not None and self.chunking not in ("auto", "rtc"):
            raise ValueError(f"LoopConfig.rtc_method {self.rtc_method!r} asks for real-time "
                             f"chunking, but chunking is {self.chunking!r}")  # fmt: skip
        if self.rtc_method not in (None, "guided", "trained"):
            raise ValueError(f"LoopConfig.rtc_method is guided or trained, got {self.rtc_method!r}")
        if self.execution_horizon is not None and self.execution_horizon < 1:
            raise ValueError(f"LoopConfig.execution_horizon must be at least 1, "
                             f"got {self.execution_horizon}")  # fmt: skip


def execution_horizon(config: LoopConfig, contract: ServerContract) -> int:
    """``s``: the configured override, else the server's (its checkpoint's) value."""
    return config.execution_horizon or contract.execution_horizon


@dataclass(frozen=True)
class Exchange:
    """One observation and what became of its reply."""

    k_obs: int
    t_capture: float
    t_reply: float
    status: str  # the queue's push status, "discarded_stale" or "rejected_invalid"
    delay_steps: int
    stale_dropped: int
    server_infer_ms: float | None

    @property
    def round_trip_ms(self) -> float:
        return (self.t_reply - self.t_capture) * 1e3


@dataclass
class _Return:
    path: F32
    k0: int
    finished_at: float | None = None


@dataclass
class LoopStats:
    exchanges: list[Exchange] = field(default_factory=list)
    reconnects: int = 0  # successful reconnections
    link_losses: int = 0
    discarded_stale: int = 0
    done_sent: bool = False


class ObservationLoop:
    def __init__(
        self,
        link: PolicyLink,
        arm: ArmPort,
        guard: StallGuard,
        cameras: CameraRig,
        states: StateSource,
        config: LoopConfig,
        contract: ServerContract,
        *,
        plan_return: Callable[[F32], F32],
        check_server: Callable[[dict[str, Any]], ServerContract],
        judge: TaskJudge | None = None,
        backoff: Backoff | None = None,
        clock: Callable[[], float] = time.monotonic,
        pause: Callable[[], bool] | None = None,
        on_capture: Callable[[Capture, float], None] | None = None,
        watch: Callable[[], None] | None = None,
    ) -> None:
        self.link, self.arm, self.guard = link, arm, guard
        self.cameras, self.states, self.judge = cameras, states, judge
        self.config, self.contract = config, contract
        self._plan_return, self._check_server = plan_return, check_server
        self.backoff = backoff or Backoff()
        self.clock = clock
        self._pause, self._on_capture = pause, on_capture
        self.watch = watch
        self.period = 1.0 / config.action_hz
        self.phase = Phase.STARTING
        self.stats = LoopStats()
        self.error: BaseException | None = None
        self.outcome: str | None = None  # the judge's outcome, or "time_limit"
        self.grounding: dict[str, Any] | None = None
        self.cue: F32 | None = None
        self.first_frame: npt.NDArray[np.uint8] | None = None
        self.link_error = ""
        self._t0: float | None = None
        self._t_end: float | None = None
        self._t_done: float | None = None
        self._next_obs = -math.inf
        self._next_attempt = 0.0
        self._resumed_phase = Phase.STARTING
        self._send_first_frame = True
        self._fresh_first_frame = True
        self._return: _Return | None = None
        self._paused = False
        self._fence = 0  # bumped by pause_inference: replies captured before it are dropped
        self._skip_rtc = False  # set from any thread, handed to the scheduler at capture
        self._seen_flushes = (guard.epoch, self._fence)
        self.scheduler = ChunkScheduler(self._scheduler_config())

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    @property
    def started_at(self) -> float | None:
        """Clock time of the first update (the episode's time limit counts from it)."""
        return self._t0

    @property
    def task_ended_at(self) -> float | None:
        """Clock time the task ended (before the return), or None."""
        return self._t_end

    @property
    def finished_at(self) -> float | None:
        return self._t_done

    @property
    def elapsed_s(self) -> float:
        return 0.0 if self._t0 is None else self.clock() - self._t0

    @property
    def execution_horizon(self) -> int:
        """``s``: actions executed from each chunk before the next one is asked for."""
        return execution_horizon(self.config, self.contract)

    def _scheduler_config(self) -> SchedulerConfig:
        # Resolved against the current contract: a reconnect may find another server.
        mode, method = chunking_for(self.config.chunking, self.config.rtc_method, self.contract)
        return SchedulerConfig(
            self.contract.horizon, self.execution_horizon, mode, rtc_method=method
        )

    def _note_flushes(self) -> None:
        """A stall flush (the tick's guard) or a pause since last seen voids the replies in
        flight: tell the scheduler, which drops them."""
        seen = (self.guard.epoch, self._fence)
        if seen != self._seen_flushes:
            self._seen_flushes = seen
            self.scheduler.flush()

    def reground(self) -> None:
        """The next observation carries a newly captured full frame (the base moved)."""
        self._send_first_frame = True
        self._fresh_first_frame = True

    # The staging sequencer's InferenceControl (cueflow_rt.bridge.staging.ports); any thread.

    def pause_inference(self) -> None:
        """No observations until resumed; a reply in flight is dropped when it arrives."""
        self._paused = True
        self._fence += 1

    def resume_inference(self) -> None:
        self._paused = False

    def drop_rtc_leftover(self) -> None:
        """The next observation carries no real-time-chunking leftover (a fresh plan)."""
        self._skip_rtc = True

    def request_reground(self) -> None:
        self.reground()

    # --- the step -------------------------------------------------------------------------------

    def update(self) -> float:
        """Do what is due now; return when the next call is due. Raises the typed error that
        ended the task (the phase is then FAILED)."""
        if self.finished:
            return math.inf
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        try:
            return self._update(now)
        except BaseException as error:
            self.phase, self.error = Phase.FAILED, error
            raise

    def _update(self, now: float) -> float:
        if self.phase is Phase.RETURNING:
            return self._returning(now)
        if self.watch is not None:
            self.watch()
        ended = self._task_ended(now)
        if ended is not None:
            self._end_task(now, ended)
            return now + self.period
        if self.phase is Phase.RECONNECTING:
            return self._reconnect(now)
        if now < self._next_obs:
            return self._next_obs
        self._next_obs = now + self.period
        if self._paused or (self._pause is not None and self._pause()):
            return self._next_obs
        return self._exchange(now)

    def _task_ended(self, now: float) -> str | None:
        assert self._t0 is not None
        if self.judge is not None:
            outcome = self.judge.judge(now - self._t0)
            if outcome is not None:
                return outcome
        if now - self._t0 >= self.config.episode_time_limit_s:
            return "time_limit"
        return None

    # --- observations -------------------------------------------------------------------------

    def _observation(self, capture: Capture, state: F32) -> dict[str, Any]:
        obs: dict[str, Any] = {
            "observation/images": np.ascontiguousarray(capture.views, dtype=np.uint8),
            "observation/state": np.asarray(state, dtype=np.float32),
            "prompt": self.config.instruction,
            "task/id": self.config.task_id,
        }
        if self._send_first_frame:
            if capture.first_frame is not None:
                self.first_frame = np.ascontiguousarray(capture.first_frame)
            assert self.first_frame is not None
            obs["task/first_frame"] = self.first_frame
        return obs

    def _exchange(self, now: float) -> float:
        queue = self.arm.queue
        state = self.states.state()
        if queue is None or state is None:
            return now + 0.01  # no feedback yet: try again shortly
        first = self._send_first_frame
        want_full = first and (self._fresh_first_frame or self.first_frame is None)
        self._note_flushes()
        if self._skip_rtc:
            self._skip_rtc = False
            self.scheduler.drop_rtc_leftover()
        request = self.scheduler.capture(queue)  # the stamp and the leftover: one instant
        capture = self.cameras.capture(now, full_frame=want_full)
        if want_full and capture.first_frame is None:
            raise CameraError("the cameras gave no full frame for grounding")
        obs = {**self._observation(capture, state), **request.fields}
        if self._on_capture is not None:
            self._on_capture(capture, now)
        timeout = self.config.first_request_timeout_s if first else self.config.request_timeout_s
        try:
            reply = self.link.infer(obs, timeout)
        except LinkError as error:
            self.scheduler.link_lost()
            return self._lost(now, error)
        except ServerError as error:
            raise ServerRefusedError(f"the server refused an observation: {error}") from error
        self._note_flushes()
        if self.scheduler.arrived(request) is Arrival.DISCARDED_STALE:
            # Paused or stalled while the request was out: computed for a world left behind.
            self.stats.discarded_stale += 1
            self._record(request.k_obs, now, self.clock(), "discarded_stale", 0, 0, None)
        else:
            self._deliver(reply, request, now, first)
        self._next_obs = self.scheduler.next_capture_time(now, request.k_obs, self.period)
        return self._next_obs

    def _deliver(self, reply: dict[str, Any], request: Request, t_capture: float,
                 first: bool) -> None:  # fmt: skip
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2 or actions.shape[1] != N_DIM:
            shape = getattr(actions, "shape", None)
            raise ServerRefusedError(f"malformed reply: actions {shape}, expected (H, {N_DIM})")
        grounding = reply.get("grounding")
        if actions.shape[0] == 0:
            g = grounding if isinstance(grounding, dict) else {}
            raise TaskRefusedError(
                f"System 2 did not ground {self.config.instruction!r}: "
                f"{g.get('status', 'no status')}: {g.get('reason', 'no reason given')}"
            )
        if first:
            self._send_first_frame = self._fresh_first_frame = False
            if isinstance(grounding, dict):
                self.grounding = dict(grounding)
            cue = reply.get("cue")
            self.cue = None if cue is None else np.asarray(cue, dtype=np.float32)
        if actions.shape[0] != self.contract.horizon:
            raise ServerRefusedError(f"malformed reply: {actions.shape[0]} actions, the server "
                                     f"declared a horizon of {self.contract.horizon}")  # fmt: skip
        t_reply = self.clock()
        timing = reply.get("server_timing")
        infer_ms = float(timing["infer_ms"]) if isinstance(timing, dict) else None
        k_obs = request.k_obs
        queue = self.arm.queue
        assert queue is not None
        stamp = self.scheduler.stamp(request, queue)  # k_obs, or the arrival step in sync
        # The next chunk is due s steps after the stamp (its request goes out d steps sooner
        # unless in sync): the stall guard and the arm's command timeout count from then.
        next_due = t_capture + (stamp - k_obs + self.execution_horizon) * self.period
        chunk = self.scheduler.rows(np.asarray(actions, dtype=np.float32))
        try:
            result = self.arm.push_chunk(chunk, stamp, next_due=next_due)
        except CueflowError:  # non-finite or malformed: refused by the queue, never executed
            self._record(k_obs, t_capture, t_reply, "rejected_invalid", 0, 0, infer_ms)
            return
        self.scheduler.pushed(request, result, queue, stamp)
        if result.accepted:
            self.guard.fresh(t_reply, next_due=next_due)
            self.phase = Phase.RUNNING
        self._record(k_obs, t_capture, t_reply, result.status, result.delay_steps,
                     result.stale_dropped, infer_ms)  # fmt: skip

    def _record(self, k: int, t0: float, t1: float, status: str, d: int, stale: int,
                infer_ms: float | None) -> None:  # fmt: skip
        self.stats.exchanges.append(Exchange(k, t0, t1, status, d, stale, infer_ms))

    # --- the link -------------------------------------------------------------------------------

    def _lost(self, now: float, error: Exception) -> float:
        self.link_error = str(error)
        self.stats.link_losses += 1
        self._resumed_phase = self.phase if self.phase is not Phase.RECONNECTING else Phase.RUNNING
        self.phase = Phase.RECONNECTING
        self.backoff.reset()
        return self._schedule_attempt(now)

    def _schedule_attempt(self, now: float) -> float:
        delay = self.backoff.next_delay()
        if delay is None:
            raise LinkLostError(
                f"no policy server after {self.backoff.max_attempts} reconnection attempts "
                f"({self.link_error}); the arm holds its pose. Check the server, then restart"
            )
        self._next_attempt = now + delay
        return self._next_attempt

    def _reconnect(self, now: float) -> float:
        if now < self._next_attempt:
            return self._next_attempt
        try:
            self.link.reconnect()
        except LinkError as error:
            self.link_error = str(error)
            return self._schedule_attempt(now)
        # The server may have changed under us: check it again before using its actions.
        self.contract = self._check_server(self.link.metadata)
        if self._scheduler_config() != self.scheduler.config:
            self.scheduler = ChunkScheduler(self._scheduler_config())
        self.stats.reconnects += 1
        self._send_first_frame = True  # a restarted server has forgotten the task
        self.phase = self._resumed_phase
        self._next_obs = now
        return now

    # --- the end of the task ------------------------------------------------------------------

    def _end_task(self, now: float, outcome: str) -> None:
        self.outcome = outcome
        self._t_end = now
        if self.phase is not Phase.RECONNECTING:
            self._send_done(now)
        state = self.states.state()
        if state is None:
            raise ReturnMotionError("no joint feedback to plan the return to the waiting pose")
        queue = self.arm.queue
        assert queue is not None
        self._return = _Return(self._plan_return(state), queue.next_step)
        self.phase = Phase.RETURNING
        self._next_obs = now + self.period
        self._push_return(now)

    def _send_done(self, now: float) -> None:
        """The zero-cue signal; its reply is not executed (best effort: the task is over)."""
        state = self.states.state()
        if state is None:
            return
        capture = self.cameras.capture(now, full_frame=False)
        obs = self._observation(capture, state)
        obs.pop("task/first_frame", None)
        obs["task/done"] = True
        try:
            self.link.infer(obs, self.config.done_timeout_s)
            self.stats.done_sent = True
        except (LinkError, ServerError) as error:
            self.link_error = str(error)

    def _push_return(self, now: float) -> None:
        plan = self._return
        queue = self.arm.queue
        assert plan is not None and queue is not None
        k = queue.next_step
        i = min(max(k - plan.k0, 0), len(plan.path) - 1)
        result = self.arm.push_chunk(plan.path[i:], k)
        if result.accepted:
            self.guard.fresh(now)

    def _returning(self, now: float) -> float:
        if self.judge is not None and self._t0 is not None:
            self.judge.judge(now - self._t0)  # keep the world (and its rules) in step
        if now < self._next_obs:
            return self._next_obs
        self._next_obs = now + self.period
        self._push_return(now)
        plan, queue = self._return, self.arm.queue
        assert plan is not None and queue is not None
        if queue.next_step - plan.k0 < len(plan.path):
            return self._next_obs
        state = self.states.state()
        goal = plan.path[-1, :6]
        if state is not None and float(np.max(np.abs(state[:6] - goal))) <= (
            self.config.arrive_tolerance_rad
        ):
            self.phase = Phase.DONE
            self._t_done = now
            return math.inf
        if plan.finished_at is None:
            plan.finished_at = now
        elif now - plan.finished_at > self.config.settle_timeout_s:
            raise ReturnMotionError(
                f"the arm did not reach the waiting pose {goal.round(3).tolist()} within "
                f"{self.config.settle_timeout_s} s of the end of the return path"
            )
        return self._next_obs
