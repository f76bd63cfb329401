"""What mobile-base staging drives, as Protocols the bridge process plugs into, plus the arm-side
adapter over :class:`~cueflow_rt.arm.bridge.ArmBridge` and a simulated base for tests and the
demo.

* :class:`InferenceControl`: the observation/inference loop (pause, resume, drop the
  real-time-chunking leftover, re-ground on the next first frame).
* :class:`ArmPort`: the bridge's action queue (flush, push a scripted plan, what is left of it).
* :class:`BaseMotionSource`: the mobile base's motion flag.
* :class:`Navigation`: that flag plus the drive to the placement site, as the bridge's loop
  (:mod:`cueflow_rt.bridge.staging.driver`) asks for it and waits for it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import ChunkQueue
from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.arm.errors import LifecycleError
from cueflow_rt.bridge.staging.grasp import GripperFeedback, gripper_feedback

__all__ = [
    "ArmFeedback",
    "ArmPort",
    "BaseMotionSource",
    "BridgeArmPort",
    "InferenceControl",
    "Navigation",
    "SimulatedBase",
]

FloatArray = npt.NDArray[np.float64]


class InferenceControl(Protocol):
    """The inference side of the bridge process."""

    def pause_inference(self) -> None:
        """Stop sending observations; a reply to one sent before the pause must never reach
        the action queue afterwards (the queue's flush fences older stamps, not same-step ones)."""

    def resume_inference(self) -> None:
        """Send observations again; the next one starts a fresh plan."""

    def drop_rtc_leftover(self) -> None:
        """Forget the real-time-chunking prefix (the previous chunk's unexecuted actions): it
        was planned for the world before the pause and must not be frozen into the next chunk."""

    def request_reground(self) -> None:
        """Run System 2 again on the next full first frame (the scene moved relative to the
        robot) before the next chunk is computed."""


class ArmPort(Protocol):
    """The arm bridge's action queue, as staging uses it."""

    def flush_queue(self) -> int:
        """Drop every planned action (the arm holds its last target); the steps dropped."""

    def push_actions(self, actions: npt.NDArray[np.float32]) -> bool:
        """Queue (H, 7) actions from the next action step on; whether they were accepted."""

    def buffered_steps(self) -> int:
        """Planned action steps not executed yet."""

    def hold_target(self) -> FloatArray:
        """(7,) the target the arm holds when nothing is planned (the last executed action)."""


class BaseMotionSource(Protocol):
    def base_moving(self) -> bool | None:
        """True while the base moves, False while it stands still, None when unknown (no
        fresh report): staging treats unknown as moving."""


class Navigation(BaseMotionSource, Protocol):
    """The base as the bridge's loop drives staging with it (called on the tick thread)."""

    def poll(self) -> None:
        """Once per control cycle: take in the base's newest report."""

    def navigate_to_placement(self) -> None:
        """The object is at the holding pose: start the drive to the placement site (a
        navigation goal, or a prompt to the operator who drives)."""

    def arrived(self) -> bool:
        """The drive the last :meth:`navigate_to_placement` started is over."""


@dataclass(frozen=True, slots=True, eq=False)
class ArmFeedback:
    """One cycle's view of the arm from the bridge's aggregator: the gripper reading and the
    newest joints with their age."""

    gripper: GripperFeedback | None
    joints: FloatArray | None  # (6,) rad
    joints_age_s: float | None


class BridgeArmPort:
    """:class:`ArmPort` over an :class:`ArmBridge` in the same thread as its tick (call from
    ``run``'s ``on_tick``), and the per-cycle :class:`ArmFeedback` from its link."""

    def __init__(self, bridge: ArmBridge) -> None:
        self.bridge = bridge

    def _queue(self) -> ChunkQueue:
        queue = self.bridge.queue
        if queue is None:
            raise LifecycleError("staging needs an activated bridge (no action queue yet)")
        return queue

    def flush_queue(self) -> int:
        return self._queue().flush()

    def push_actions(self, actions: npt.NDArray[np.float32]) -> bool:
        return self.bridge.push_chunk(actions, self._queue().next_step).accepted

    def buffered_steps(self) -> int:
        return self._queue().buffered_steps

    def hold_target(self) -> FloatArray:
        return np.asarray(self._queue().hold_target, dtype=np.float64)

    def feedback(self) -> ArmFeedback:
        link = self.bridge.link
        now = link.clock()
        state = link.aggregator.state(now)
        joints = state.joints_rad
        q = None if joints is None else np.asarray(joints, dtype=np.float64)
        return ArmFeedback(gripper_feedback(state, now), q, state.joints_age_s)


class SimulatedBase:
    """A mobile base for tests and the demo: it stands still until told to drive, then moves
    for a given number of :meth:`step` calls (one per control cycle) and stops on its own, as a
    teleoperated or map-based drive to the placement site would. ``report_lost`` makes its
    motion flag unknown (a base that stopped reporting)."""

    def __init__(self, drive_cycles: int = 200) -> None:
        if drive_cycles < 1:
            raise ValueError(f"a drive lasts at least one cycle, got {drive_cycles}")
        self.drive_cycles = drive_cycles  # how long navigate_to_placement() drives
        self._remaining = 0
        self._lost = False
        self.drives = 0
        self.arrivals = 0

    def drive(self, cycles: int) -> None:
        if cycles < 1:
            raise ValueError(f"a drive lasts at least one cycle, got {cycles}")
        self._remaining = cycles
        self.drives += 1

    def step(self) -> None:
        if self._remaining > 0:
            self._remaining -= 1
            if self._remaining == 0:
                self.arrivals += 1

    # Navigation: one cycle per poll, a drive of drive_cycles to the placement site.

    def poll(self) -> None:
        self.step()

    def navigate_to_placement(self) -> None:
        self.drive(self.drive_cycles)

    def arrived(self) -> bool:
        return self.drives > 0 and self.arrivals >= self.drives

    def report_lost(self, lost: bool = True) -> None:
        self._lost = lost

    def base_moving(self) -> bool | None:
        if self._lost:
            return None
        return self._remaining > 0
