"""Mobile-base staging: grasp, stow for transport, wait for the drive, re-ground, place.

The paper's mobile runs (appendix, "Ours") split a delivery into three stages: the base stands
still while the policy grasps; once the gripper holds the object, inference pauses and a fixed
arm motion brings it to a holding pose for transport; the base is driven (by hand or by a
navigation stack) to the placement site; inference resumes for the placement. This module is
that sequence as a state machine with one :meth:`StagingSequencer.update` per control cycle::

    IDLE --start()--> MANIPULATING --grasp--> PLANNING_STOW --checked--> STOWING
        --at the holding pose--> WAITING_FOR_NAVIGATION --navigation_done()--> PLACING
        --released--> DONE

    MANIPULATING / PLACING --base moves--> INTERRUPTED --resume()--> (where it was)
    PLANNING_STOW --a check fails--> STOW_REFUSED          (abort() from anywhere -> IDLE)
    PLANNING_STOW / STOWING / WAITING_FOR_NAVIGATION --grasp lost--> GRASP_LOST

* On the grasp: pause inference, flush the arm's action queue, drop the real-time-chunking
  leftover, in that order, so nothing planned for the grasp scene moves the arm afterwards.
  Then the scripted move (:mod:`cueflow_rt.bridge.staging.stow`) is checked, a bounded number
  of poses per cycle, and only a plan that passed every check is queued; the bridge sends it
  through its own limits, Ruckig and step clamp. While the move ends and the base drives, the
  holding pose is re-queued as the plan runs out, so the bridge keeps tracking it rather than
  timing out into its no-fresh-chunk hold.
* Manipulation never runs while the base reports motion (or reports nothing): ``start()``,
  ``resume()`` and ``navigation_done()`` raise :class:`BaseMovingError`, and a base that starts
  moving during manipulation interrupts it (inference paused, queue flushed: the arm holds).
* Every resume after the base moved requests a re-ground first: the first frame the cue was
  grounded on shows a scene the robot has left.

The cycle never raises: it returns a :class:`StagingStatus` (state, this cycle's events, the
grasp detector's status). The operator's calls raise typed errors when they cannot do what was
asked.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.staging.grasp import (
    GraspDetector,
    GraspStatus,
    GripperFeedback,
    gripper_feedback,
    staging_settings,
)
from cueflow_rt.bridge.staging.ports import (
    ArmFeedback,
    ArmPort,
    BaseMotionSource,
    BridgeArmPort,
    InferenceControl,
    SimulatedBase,
)
from cueflow_rt.bridge.staging.stow import StowPlan, StowPlanner, plan_stow
from cueflow_rt.config import ArmProfile, BaseProfile, ProfileError

__all__ = [
    "ArmFeedback",
    "ArmPort",
    "BaseMotionSource",
    "BaseMovingError",
    "BridgeArmPort",
    "GraspDetector",
    "GraspStatus",
    "GripperFeedback",
    "InferenceControl",
    "SimulatedBase",
    "StagingError",
    "StagingEvent",
    "StagingSequencer",
    "StagingState",
    "StagingStateError",
    "StagingStatus",
    "StowPlan",
    "StowPlanner",
    "gripper_feedback",
    "plan_stow",
]

N_JOINTS = 6
KEEPALIVE_S = 0.5  # length of each re-queued holding plan


class StagingError(CueflowError):
    """Base of the staging sequence's errors."""


class BaseMovingError(StagingError):
    """Manipulation was asked for while the base moves (or does not report its motion). Wait
    until it reports standing still, then call again."""


class StagingStateError(StagingError):
    """A staging call in a state that does not allow it (e.g. ``navigation_done()`` before the
    object is at the holding pose)."""


class StagingState(enum.Enum):
    IDLE = "idle"  # not started: staging drives nothing
    MANIPULATING = "manipulating"  # inference runs, the base stands still; watching for a grasp
    PLANNING_STOW = "planning_stow"  # grasped: inference paused, queue flushed, move being checked
    STOWING = "stowing"  # the checked move to the holding pose runs
    WAITING_FOR_NAVIGATION = "waiting_for_navigation"  # at the holding pose; the base may drive
    PLACING = "placing"  # re-grounded, inference runs again; watching for the release
    DONE = "done"  # the object was let go at the placement site
    INTERRUPTED = "interrupted"  # the base moved during manipulation: paused, the arm holds
    STOW_REFUSED = "stow_refused"  # the move failed a check: nothing queued, the arm holds
    GRASP_LOST = "grasp_lost"  # the object was lost on the way: inference stays paused


class StagingEvent(enum.Enum):
    NONE = "none"
    GRASP_DETECTED = "grasp_detected"  # inference paused, queue and leftover flushed
    STOW_STARTED = "stow_started"  # the checked move was queued
    STOW_REFUSED = "stow_refused"  # ``refusal`` says why
    HOLDING_POSE_REACHED = "holding_pose_reached"
    BASE_MOVED = "base_moved"  # manipulation interrupted
    GRASP_LOST = "grasp_lost"
    PLACED = "placed"


@dataclass(frozen=True, slots=True)
class StagingStatus:
    state: StagingState  # after this cycle
    events: tuple[StagingEvent, ...]  # what this cycle did, in order (usually none)
    grasp: GraspStatus

    @property
    def event(self) -> StagingEvent:
        """The last event of this cycle, or NONE."""
        return self.events[-1] if self.events else StagingEvent.NONE


_MANIPULATION = (StagingState.MANIPULATING, StagingState.PLACING)
_CARRYING = (
    StagingState.PLANNING_STOW,
    StagingState.STOWING,
    StagingState.WAITING_FOR_NAVIGATION,
)


class StagingSequencer:
    """The staging sequence for one arm on one base. Call :meth:`update` once per control cycle
    (e.g. from :meth:`ArmBridge.run`'s ``on_tick``) and the operator calls from the same thread."""

    def __init__(
        self,
        arm_profile: ArmProfile,
        base_profile: BaseProfile,
        *,
        arm: ArmPort,
        inference: InferenceControl,
        base: BaseMotionSource,
        kinematics: PiperKinematics | None = None,
        checks_per_update: int = 16,
        refresh_s: float | None = None,
    ) -> None:
        self.profile = arm_profile
        self.kinematics = kinematics or PiperKinematics(arm_profile)
        self.holding_q = _checked_holding_pose(arm_profile, base_profile, self.kinematics)
        self.arm = arm
        self.inference = inference
        self.base = base
        self.checks_per_update = max(1, checks_per_update)
        self.detector = GraspDetector(arm_profile)
        self.state = StagingState.IDLE
        self.refusal = ""  # why the last stow was refused
        self.plan: StowPlan | None = None  # the last stow plan checked
        self.keepalive_pushes = 0
        self._planner: StowPlanner | None = None
        self._keepalive: npt.NDArray[np.float32] | None = None
        self._resume_to = StagingState.MANIPULATING
        settings = staging_settings(arm_profile)
        self._tolerance = settings.holding_tolerance
        self._max_age = settings.feedback_max_age_s
        steps = max(2, int(np.ceil(KEEPALIVE_S * arm_profile.rates.action_hz)))
        self._keepalive_steps = steps
        # The bridge holds when no fresh plan arrived for command_timeout_s; a scripted move is
        # re-asserted well inside that, so a move longer than the timeout is not braked midway.
        # A caller with a shorter watchdog of its own (the bridge loop's stall guard) passes
        # ``refresh_s`` inside it.
        refresh = arm_profile.safety.command_timeout_s / 4
        if refresh_s is not None:
            refresh = min(refresh, refresh_s)
        self._refresh_cycles = max(1, int(refresh * arm_profile.rates.command_hz))
        self._since_push = 0
        self._stow_actions: npt.NDArray[np.float32] | None = None

    # --- operator calls -------------------------------------------------------------------------

    def start(self) -> None:
        """IDLE -> MANIPULATING: inference runs (the base must stand still)."""
        self._require(StagingState.IDLE, "start")
        self._require_still("start")
        self.detector.reset()
        self.inference.resume_inference()
        self.state = StagingState.MANIPULATING

    def navigation_done(self) -> None:
        """WAITING_FOR_NAVIGATION -> PLACING: the base is at the placement site. Re-ground on
        the next first frame, then resume inference for the placement."""
        self._require(StagingState.WAITING_FOR_NAVIGATION, "navigation_done")
        self._require_still("navigation_done")
        self._keepalive = None  # the policy's next chunk takes over from the holding pose
        self.inference.request_reground()
        self.inference.resume_inference()
        self.state = StagingState.PLACING

    def resume(self) -> None:
        """INTERRUPTED -> where it was, after a re-ground (the base moved)."""
        self._require(StagingState.INTERRUPTED, "resume")
        self._require_still("resume")
        # Judge the grip afresh: a grasp confirmed while interrupted must still start the stow.
        self.detector.reset()
        self.inference.request_reground()
        self.inference.resume_inference()
        self.state = self._resume_to

    def abort(self) -> None:
        """Any state -> IDLE: inference paused, the queue and the leftover flushed (the arm
        holds where it is). The operator takes over."""
        if self.state is not StagingState.IDLE:
            self._halt()
        self._planner = None
        self._keepalive = None
        self._stow_actions = None
        self.state = StagingState.IDLE

    # --- the cycle ------------------------------------------------------------------------------

    def update(self, feedback: ArmFeedback) -> StagingStatus:
        state = self.state
        if state is StagingState.IDLE:
            return StagingStatus(state, (), GraspStatus.STALE)
        grasp = self.detector.update(feedback.gripper)
        events: list[StagingEvent] = []
        if state in _MANIPULATION:
            if self.base.base_moving() is not False:
                self._halt()
                self._resume_to = state
                self.state = StagingState.INTERRUPTED
                events.append(StagingEvent.BASE_MOVED)
            elif state is StagingState.MANIPULATING and grasp is GraspStatus.GRASP_DETECTED:
                self._begin_stow(feedback)
                events.append(StagingEvent.GRASP_DETECTED)
            elif state is StagingState.PLACING and grasp is GraspStatus.GRASP_LOST:
                self.state = StagingState.DONE
                events.append(StagingEvent.PLACED)
        elif state in _CARRYING and grasp is GraspStatus.GRASP_LOST:
            self._planner = None  # a plan still being checked is never queued
            self.state = StagingState.GRASP_LOST
            events.append(StagingEvent.GRASP_LOST)

        if self.state is StagingState.PLANNING_STOW:
            checked = self._advance_plan()
            if checked is not StagingEvent.NONE:
                events.append(checked)
        elif self.state is StagingState.STOWING and self._at_holding_pose(feedback):
            self.state = StagingState.WAITING_FOR_NAVIGATION
            events.append(StagingEvent.HOLDING_POSE_REACHED)
        self._keep_holding()
        return StagingStatus(self.state, tuple(events), grasp)

    # --- internals ------------------------------------------------------------------------------

    def _keep_holding(self) -> None:
        """While a checked move owns the arm: re-queue what is left of it every few cycles (the
        same actions, for the same steps), and the holding pose once it runs out."""
        if self._keepalive is None or self._stow_actions is None:
            return
        self._since_push += 1
        remaining = self.arm.buffered_steps()
        if remaining > 1 and self._since_push < self._refresh_cycles:
            return
        # The queue holds only this plan (inference paused, flushed before it): its last
        # ``remaining`` actions are the ones still ahead.
        if 1 < remaining <= len(self._stow_actions):
            actions = self._stow_actions[-remaining:]
        else:
            actions = self._keepalive
            self._stow_actions = self._keepalive  # from now on the plan is the holding pose
        if self.arm.push_actions(actions):
            self.keepalive_pushes += 1
        self._since_push = 0

    def _halt(self) -> None:
        """Pause inference, flush the queue, drop the leftover: nothing planned so far runs."""
        self.inference.pause_inference()
        self.arm.flush_queue()
        self.inference.drop_rtc_leftover()

    def _begin_stow(self, feedback: ArmFeedback) -> None:
        self._halt()
        self.state = StagingState.PLANNING_STOW
        q, age = feedback.joints, feedback.joints_age_s
        if q is None or age is None or not age <= self._max_age:
            self._planner = None
            self._refuse("no fresh joint feedback to start the move from")
            return
        # The grip the policy commanded (the queue's last executed action), never wider than the
        # jaws measure now: the move keeps squeezing what it holds.
        grip = float(self.arm.hold_target()[N_JOINTS])
        if feedback.gripper is not None:
            grip = min(grip, feedback.gripper.width_m)
        self._planner = StowPlanner(q, self.holding_q, grip, self.profile, self.kinematics)

    def _advance_plan(self) -> StagingEvent:
        if self._planner is None:
            return StagingEvent.NONE
        plan = self._planner.advance(self.checks_per_update)
        if plan is None:
            return StagingEvent.NONE
        self._planner = None
        self.plan = plan
        if not plan.ok:
            return self._refuse(plan.reason)
        if not self.arm.push_actions(plan.actions):
            return self._refuse("the action queue refused the move")
        hold = plan.actions[-1]
        self._keepalive = np.tile(hold, (self._keepalive_steps, 1)).astype(np.float32)
        self._stow_actions = plan.actions
        self._since_push = 0
        self.state = StagingState.STOWING
        return StagingEvent.STOW_STARTED

    def _refuse(self, reason: str) -> StagingEvent:
        self.refusal = reason
        self.state = StagingState.STOW_REFUSED
        return StagingEvent.STOW_REFUSED

    def _at_holding_pose(self, feedback: ArmFeedback) -> bool:
        q, age = feedback.joints, feedback.joints_age_s
        if q is None or age is None or not age <= self._max_age:
            return False
        return bool(np.max(np.abs(np.asarray(q) - self.holding_q)) <= self._tolerance)

    def _require(self, state: StagingState, call: str) -> None:
        if self.state is not state:
            raise StagingStateError(
                f"{call}() needs the {state.value} state; staging is {self.state.value}"
            )

    def _require_still(self, call: str) -> None:
        moving = self.base.base_moving()
        if moving is None:
            raise BaseMovingError(
                f"{call}(): the base does not report whether it moves; manipulation runs only "
                "on a base known to stand still"
            )
        if moving:
            raise BaseMovingError(
                f"{call}(): the base is moving; manipulation runs only while it stands still"
            )


def _checked_holding_pose(
    arm: ArmProfile, base: BaseProfile, kinematics: PiperKinematics
) -> npt.NDArray[np.float64]:
    """The base profile's holding pose, refused (ProfileError) unless this arm may hold it."""
    if not base.stationary_while_manipulating:
        raise ProfileError(
            base.source,
            "stationary_while_manipulating",
            "staging needs a base that stands still while the arm manipulates",
        )
    if not base.holding_keeps_grip:
        raise ProfileError(
            base.source,
            "holding_pose.keeps_grip",
            "staging carries the object in the grip it has: no holding width is defined",
        )
    q = np.asarray(base.holding_pose, dtype=np.float64)
    if np.any(q < arm.limits.safe_lower) or np.any(q > arm.limits.safe_upper):
        raise ProfileError(
            base.source,
            "holding_pose.joints",
            f"outside arm {arm.name!r}'s joint limits less their margin",
        )
    hits = kinematics.keep_out_hits(q)
    if hits:
        raise ProfileError(
            base.source,
            "holding_pose.joints",
            f"puts {hits[0].point} into arm {arm.name!r}'s keep-out box {hits[0].box}",
        )
    return q
