"""Mobile-base staging in the bridge's loop: the sequencer on the 200 Hz tick, the observation
loop as the inference it pauses and resumes.

:class:`StagingDriver` is the tick's ``on_tick`` hook when the arm profile's ``[staging]`` is
enabled. Each cycle it feeds the sequencer
(:class:`~cueflow_rt.bridge.staging.sequencer.StagingSequencer`) the gripper and joint feedback
of that tick, and plays the base's side of the sequence:

* inference waits until the base reports standing still, then staging starts (manipulation never
  runs on a moving base, or on one that does not report);
* grasp detected: the sequencer pauses the loop, flushes the queue, drops the real-time-chunking
  leftover and queues the checked move to the holding pose;
* at the holding pose: the driver asks the base to drive to the placement site and waits; the
  holding pose stays queued while it drives;
* arrived and standing still: the loop re-grounds on a new first frame and resumes (placement);
* the base moves during manipulation: paused until it stands still, then re-grounded and resumed.

A refused move or an object lost on the way cannot be carried on: the driver records a typed
:class:`~cueflow_rt.bridge.errors.StagingFailedError` and the loop raises it on its own thread
(:meth:`StagingDriver.check`), so the task ends with the arm stopped and held, powered. Raising
on the tick thread instead would count as an exception in user code, whose tier is an e-stop.

Once the loop's task is over (the return to the waiting pose) the driver does nothing: the
return path owns the queue from then on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.bridge import ArmBridge, TickResult
from cueflow_rt.bridge.errors import StagingFailedError
from cueflow_rt.bridge.observation_loop import ObservationLoop, Phase
from cueflow_rt.bridge.policy_link import StallGuard
from cueflow_rt.bridge.staging.grasp import staging_settings
from cueflow_rt.bridge.staging.ports import BridgeArmPort, Navigation
from cueflow_rt.bridge.staging.sequencer import StagingEvent, StagingSequencer, StagingState
from cueflow_rt.config import load_base_profile

__all__ = ["GuardedArmPort", "StagingDriver", "StagingRecord", "build_staging"]

_TASK_OVER = (Phase.RETURNING, Phase.DONE, Phase.FAILED)


class GuardedArmPort(BridgeArmPort):
    """The bridge's queue for the sequencer; an accepted scripted plan counts as a fresh chunk
    for the stall guard. While inference is paused the scripted move is the arm's plan: braking
    it as a stalled policy link would stop the stow halfway."""

    def __init__(self, bridge: ArmBridge, guard: StallGuard) -> None:
        super().__init__(bridge)
        self.guard = guard

    def push_actions(self, actions: npt.NDArray[np.float32]) -> bool:
        accepted = super().push_actions(actions)
        if accepted:
            self.guard.fresh(self.bridge.clock())
        return accepted


@dataclass(frozen=True)
class StagingRecord:
    """One thing that happened in the sequence, on the bridge's clock."""

    t: float
    event: str  # a StagingEvent value, or "started" / "navigating" / "resumed"


class StagingDriver:
    def __init__(
        self, sequencer: StagingSequencer, port: BridgeArmPort, base: Navigation,
        loop: ObservationLoop,
    ) -> None:  # fmt: skip
        self.sequencer, self.port, self.base, self.loop = sequencer, port, base, loop
        self.records: list[StagingRecord] = []
        self.failure: StagingFailedError | None = None
        loop.pause_inference()  # until the base is known to stand still

    @property
    def state(self) -> StagingState:
        return self.sequencer.state

    def events(self) -> list[str]:
        return [r.event for r in self.records]

    def check(self) -> None:
        """On the loop's thread: raise the failure the tick recorded, if any."""
        if self.failure is not None:
            raise self.failure

    def __call__(self, result: TickResult) -> None:
        if self.loop.phase in _TASK_OVER or self.failure is not None:
            return
        self.base.poll()
        seq, base = self.sequencer, self.base
        if seq.state is StagingState.IDLE:
            if base.base_moving() is False:
                seq.start()
                self._record("started")
            return
        status = seq.update(self.port.feedback())
        for event in status.events:
            self._record(event.value)
        if StagingEvent.HOLDING_POSE_REACHED in status.events:
            base.navigate_to_placement()
            self._record("navigating")
        state = seq.state
        still = base.base_moving() is False
        if state is StagingState.WAITING_FOR_NAVIGATION and still and base.arrived():
            seq.navigation_done()  # re-grounds, then resumes inference for the placement
            self._record("resumed")
        elif state is StagingState.INTERRUPTED and still:
            seq.resume()
            self._record("resumed")
        elif state is StagingState.STOW_REFUSED:
            self.failure = StagingFailedError(
                f"the move to the holding pose was refused: {seq.refusal}; the arm holds"
            )
        elif state is StagingState.GRASP_LOST:
            self.failure = StagingFailedError(
                "the gripper lost the object on the way to the placement; the arm holds"
            )

    def _record(self, event: str) -> None:
        self.records.append(StagingRecord(self.port.bridge.clock(), event))


def build_staging(
    arm: ArmBridge, loop: ObservationLoop, guard: StallGuard, base: Navigation
) -> StagingDriver:
    """The driver for ``arm``'s profile (``[staging]`` names the base profile); the loop raises
    its failures from then on. Uses the bridge's kinematics: the sequencer runs on the tick
    thread, as the bridge does."""
    settings = staging_settings(arm.profile)
    port = GuardedArmPort(arm, guard)
    sequencer = StagingSequencer(
        arm.profile,
        load_base_profile(settings.base),
        arm=port,
        inference=loop,
        base=base,
        kinematics=arm.kinematics,
        refresh_s=guard.stall_timeout_s / 2,  # re-queued long before the guard would brake
    )
    driver = StagingDriver(sequencer, port, base, loop)
    loop.watch = driver.check
    return driver
