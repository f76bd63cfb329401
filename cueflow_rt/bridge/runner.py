"""One task on an arm: the observation loop on its own thread, the arm bridge's 200 Hz tick on
the caller's.

The tick thread owns the bus (as :class:`~cueflow_rt.arm.bridge.ArmBridge` requires): after every
tick it publishes the measured state for the observation loop (:class:`StateBoard`), runs the
stall guard and logs commanded and measured joints. The loop thread only touches the chunk queue
(thread-safe) and the link. When the task is over, or has failed, the arm is brought to a stop
and held, powered (``deactivate``), and the loop's typed error, if any, is raised.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.bridge import ArmBridge, BridgeState, TickResult
from cueflow_rt.bridge.errors import RunInterruptedError
from cueflow_rt.bridge.observation_loop import ObservationLoop
from cueflow_rt.bridge.policy_link import StallGuard

__all__ = ["StateBoard", "TickLog", "TickSide", "measured_state", "run_task"]

F32 = npt.NDArray[np.float32]


class StateBoard:
    """The newest measured state, written by the tick thread, read by the loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state: F32 | None = None

    def publish(self, state: F32) -> None:
        with self._lock:
            self._state = state

    def state(self) -> F32 | None:
        with self._lock:
            return None if self._state is None else self._state.copy()


@dataclass
class TickLog:
    """Per tick: time, commanded (NaN when nothing was sent), measured, stall hold."""

    t: list[float] = field(default_factory=list)
    commanded: list[npt.NDArray[np.float64]] = field(default_factory=list)
    measured: list[npt.NDArray[np.float64]] = field(default_factory=list)
    held: list[bool] = field(default_factory=list)
    motion: list[str] = field(default_factory=list)
    origin: float = 0.0  # the clock time that t is counted from

    def arrays(self) -> dict[str, npt.NDArray[np.float64]]:
        return {
            "t": np.asarray(self.t, dtype=np.float64),
            "commanded": np.asarray(self.commanded, dtype=np.float64).reshape(-1, 7),
            "measured": np.asarray(self.measured, dtype=np.float64).reshape(-1, 7),
            "held": np.asarray(self.held, dtype=np.float64),
        }


def measured_state(arm: ArmBridge) -> F32 | None:
    """(7,) from the bridge's link: call on the tick thread only."""
    joints = arm.link.joints()
    if joints is None:
        return None
    width = arm.link.gripper_width
    return np.array([*joints[0], 0.0 if width is None else width], dtype=np.float32)


class TickSide:
    """What runs after every tick, on the tick thread: publish the measured state, run the
    stall guard, log commanded and measured joints, then the caller's ``on_tick``."""

    def __init__(
        self,
        arm: ArmBridge,
        guard: StallGuard,
        board: StateBoard,
        log: TickLog | None = None,
        t0: float = 0.0,
        on_tick: Callable[[TickResult], None] | None = None,
    ) -> None:
        self.arm, self.guard, self.board, self.log = arm, guard, board, log
        self.t0, self.on_tick = t0, on_tick

    def __call__(self, result: TickResult) -> None:
        now = self.arm.clock()
        measured = measured_state(self.arm)
        if measured is not None:
            self.board.publish(measured)
        held = self.guard.update(now)
        log = self.log
        if log is not None:
            sent = result.sent if result.sent is not None else np.full(7, np.nan)
            log.t.append(now - self.t0)
            log.commanded.append(np.asarray(sent, dtype=np.float64))
            log.measured.append(
                np.full(7, np.nan) if measured is None else measured.astype(np.float64)
            )
            log.held.append(held)
            log.motion.append(result.motion.value)
        if self.on_tick is not None:
            self.on_tick(result)


def run_task(
    arm: ArmBridge,
    loop: ObservationLoop,
    guard: StallGuard,
    board: StateBoard,
    *,
    log: TickLog | None = None,
    on_tick: Callable[[TickResult], None] | None = None,
    max_seconds: float | None = None,
    handle_signals: bool = True,
) -> None:
    """Run ``loop`` to its end with ``arm`` ACTIVE; leave the arm INACTIVE (stopped, powered)
    or, after an e-stop, ESTOPPED. Raises the loop's error or the bridge's fault."""
    stop = threading.Event()
    failure: list[BaseException] = []
    t0 = arm.clock()
    if log is not None:
        log.origin = t0
    state = measured_state(arm)
    if state is not None:
        board.publish(state)

    def loop_thread() -> None:
        try:
            while not stop.is_set() and not loop.finished:
                wake = loop.update()
                delay = wake - loop.clock()
                if delay > 0:
                    stop.wait(min(delay, 0.05))
        except BaseException as error:  # handed to the tick thread, which stops the arm
            failure.append(error)

    tick_side = TickSide(arm, guard, board, log, t0, on_tick)

    thread = threading.Thread(target=loop_thread, name="cueflow-observe", daemon=True)
    thread.start()
    try:
        arm.run(
            None if max_seconds is None else max_seconds,
            on_tick=tick_side,
            until=lambda: loop.finished or bool(failure),
            handle_signals=handle_signals,
        )
    finally:
        stop.set()
        thread.join(timeout=30.0)
        arm.request_hold(False)
        if arm.state is BridgeState.ACTIVE:
            arm.deactivate()
    if failure:
        raise failure[0]
    if not loop.finished:
        cap = math.inf if max_seconds is None else max_seconds
        raise RunInterruptedError(
            f"the run ended before the task (cap {cap} s; bridge {arm.state.value}, "
            f"stop fault {None if arm.stop_fault is None else arm.stop_fault.value})"
        )
