"""The scripted move to the holding pose after a grasp (mobile-base staging).

A straight line in joint space from where the arm is to the base profile's holding pose, timed
by a minimum-jerk profile whose peak velocity, acceleration and jerk stay inside
``stow_speed_scale`` times the profile's smoothing limits, one waypoint per action step. The
gripper keeps the width it was commanded to grip with (never wider than it measures now), so
the move neither drops the object nor lets go of its squeeze.

The line and the pose check are :mod:`cueflow_rt.bridge.motion`'s (the return to the waiting
pose uses the same ones). Everything is checked before anything is commanded: the start, every
waypoint, and what the bridge would command for them (the waypoints interpolated at the command
rate as the queue samples them, through a :class:`~cueflow_rt.arm.smoothing.Smoother` with the
profile's limits, starting at rest), each inside the safe joint range (vendor limits less the
margin) and clear of every keep-out box.

A plan that fails a check is refused whole, with the reason (a status value, not an exception):
the caller then sends nothing and the arm holds where it is. The bridge checks every command
again as it sends it; these checks are what lets the sequence refuse before it starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.arm.smoothing import Smoother, SmootherStatus
from cueflow_rt.bridge.motion import PoseCheck, joint_line
from cueflow_rt.bridge.staging.grasp import staging_settings
from cueflow_rt.config import ArmProfile

__all__ = ["StowPlan", "StowPlanner", "minimum_jerk_duration", "plan_stow"]

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6
# Peaks of the minimum-jerk profile s(u) = 10u^3 - 15u^4 + 6u^5 over a move of length d in time
# T: velocity 15/8 d/T, acceleration 10/sqrt(3) d/T^2, jerk 60 d/T^3.
_PEAK_V = 15.0 / 8.0
_PEAK_A = 10.0 / math.sqrt(3.0)
_PEAK_J = 60.0
# Ticks the smoother may take past the line's end to settle (lag behind the waypoints).
_SETTLE_S = 2.0


@dataclass(frozen=True)
class StowPlan:
    ok: bool
    reason: str  # why it was refused; "" when ok
    actions: npt.NDArray[
        np.float32
    ]  # (H, 7) joints rad + gripper m per action step; empty if refused
    duration_s: float
    checked_commands: int  # poses checked: the start, the waypoints, the smoothed commands


def _refused(reason: str, checked: int) -> StowPlan:
    return StowPlan(False, reason, np.zeros((0, N_JOINTS + 1), dtype=np.float32), 0.0, checked)


def _min_jerk(u: FloatArray) -> FloatArray:
    u = np.clip(u, 0.0, 1.0)
    out: FloatArray = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
    return out


def minimum_jerk_duration(distance: npt.ArrayLike, profile: ArmProfile, scale: float) -> float:
    """Shortest time for a minimum-jerk move of ``distance`` (per joint, rad) whose peaks stay
    inside ``scale`` times the smoothing limits."""
    d = np.abs(np.asarray(distance, dtype=np.float64))
    lim = profile.limits
    v = np.asarray(lim.velocity) * scale
    a = np.asarray(lim.acceleration) * scale
    j = np.asarray(lim.jerk) * scale
    t = np.maximum.reduce([_PEAK_V * d / v, np.sqrt(_PEAK_A * d / a), np.cbrt(_PEAK_J * d / j)])
    return float(np.max(t))


class StowPlanner:
    """The plan, checked a bounded number of commands per call so that the checks can run inside
    a 200 Hz cycle (one check is a kinematics pass and a keep-out test, tens of microseconds):
    call :meth:`advance` every cycle until it returns the finished :class:`StowPlan`."""

    def __init__(
        self,
        start_q: npt.ArrayLike,
        holding_q: npt.ArrayLike,
        grip_width: float,
        profile: ArmProfile,
        kinematics: PiperKinematics,
    ) -> None:
        self.profile = profile
        self._check = PoseCheck(profile, kinematics)
        self.result: StowPlan | None = None
        self.actions = np.zeros((0, N_JOINTS + 1))
        self.duration_s = 0.0
        start = np.asarray(start_q, dtype=np.float64).reshape(-1)
        goal = np.asarray(holding_q, dtype=np.float64).reshape(-1)
        if start.shape != (N_JOINTS,) or goal.shape != (N_JOINTS,):
            self._refuse(f"needs 6 joints for start and goal, got {start.shape}, {goal.shape}")
            return
        if not (np.isfinite(start).all() and np.isfinite(goal).all() and math.isfinite(grip_width)):
            self._refuse("a non-finite start, holding pose or grip width")
            return
        # The bridge holds goals inside the safe range, so a measured pose just outside it
        # (tracking lag at the margin) starts from the nearest safe pose.
        start = np.clip(start, profile.limits.safe_lower, profile.limits.safe_upper)
        grip = kinematics.limits.clamp_gripper(grip_width)
        scale = staging_settings(profile).stow_speed_scale
        action_hz = profile.rates.action_hz
        duration = max(minimum_jerk_duration(goal - start, profile, scale), 1.0 / action_hz)
        steps = math.ceil(duration * action_hz - 1e-9)
        self.duration_s = steps / action_hz
        joints = joint_line(start, goal, steps, _min_jerk)
        self.actions = np.concatenate([joints, np.full((steps, 1), grip)], axis=1)
        self._steps = steps
        # The queue samples the hold (the start, one action step before waypoint 0) and the
        # waypoints with linear interpolation; the bridge's Ruckig smooths that.
        self._points = np.vstack([np.append(start, grip), self.actions])
        self._smoother = Smoother(profile, self._points[0])
        self._ratio = action_hz / profile.rates.command_hz
        self._limit = math.ceil((self.duration_s + _SETTLE_S) * profile.rates.command_hz)
        self._next_waypoint = 0  # waypoints (and the start) are checked first
        self._tick = 0

    def _refuse(self, reason: str) -> None:
        self.result = _refused(reason, self._check.count)

    def advance(self, max_checks: int) -> StowPlan | None:
        """Run at most ``max_checks`` checks; the plan once every check is done, else None."""
        budget = max(1, max_checks)
        while self.result is None and budget > 0:
            budget -= 1
            if self._next_waypoint <= self._steps:
                k = self._next_waypoint
                self._next_waypoint += 1
                why = self._check.problem(self._points[k, :N_JOINTS])
                if why:
                    where = "the start pose" if k == 0 else f"waypoint {k}/{self._steps}"
                    self._refuse(f"{where} {why}")
                continue
            self._tick += 1
            t = min(self._tick * self._ratio, float(self._steps))
            i = min(int(t), self._steps - 1)
            target = self._points[i] + (t - i) * (self._points[i + 1] - self._points[i])
            out = self._smoother.update(target)
            why = self._check.problem(out.position[:N_JOINTS])
            if why:
                self._refuse(f"the smoothed motion {why} (command {self._tick})")
            elif t >= self._steps and out.status is SmootherStatus.REACHED:
                actions = self.actions.astype(np.float32)
                self.result = StowPlan(True, "", actions, self.duration_s, self._check.count)
            elif self._tick >= self._limit:
                self._refuse("the smoothed motion did not settle at the holding pose")
        return self.result


def plan_stow(
    start_q: npt.ArrayLike,
    holding_q: npt.ArrayLike,
    grip_width: float,
    profile: ArmProfile,
    kinematics: PiperKinematics,
) -> StowPlan:
    """Plan and check the whole move from ``start_q`` (6 measured joints) to ``holding_q``."""
    planner = StowPlanner(start_q, holding_q, grip_width, profile, kinematics)
    while True:
        plan = planner.advance(1 << 16)
        if plan is not None:
            return plan
