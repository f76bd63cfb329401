"""Scripted joint moves: the one planner behind the return to the waiting pose (end of a task)
and the stow to the holding pose (mobile-base staging,
:mod:`~cueflow_rt.bridge.staging.stow`).

Both are a straight line in joint space, eased so it starts and ends at rest, one waypoint per
action step, and both check poses the same way (:class:`PoseCheck`): inside the safe joint range
(the vendor limits less their margin) and clear of every keep-out box. A move that fails a check
is refused as a whole, never cut short or bent by hand.

The return (:func:`plan_return`) is eased by a raised cosine at a fraction of the profile's joint
speeds. Its gripper keeps the opening it has at the end of the task for the whole path: it never
closes, so the return cannot pick a bag (a delivered one included), and it never opens, so a bag
still held when the time ran out is not dropped on the way.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.errors import ReturnMotionError
from cueflow_rt.config import ArmProfile

__all__ = ["PoseCheck", "joint_line", "plan_return", "raised_cosine"]

N_JOINTS = 6
FloatArray = npt.NDArray[np.float64]
# Waypoints are computed in float64 from poses inside the range: a waypoint at the edge may land
# a rounding error outside it. That slack is far below the encoder's 1e-5 rad resolution.
_RANGE_SLACK = 1e-9


class PoseCheck:
    """One pose at a time: "" when it is inside the safe range and clear of the keep-out boxes,
    else why not. ``count`` is the number of poses checked (a stow reports it)."""

    def __init__(self, profile: ArmProfile, kinematics: PiperKinematics) -> None:
        self.lower = profile.limits.safe_lower - _RANGE_SLACK
        self.upper = profile.limits.safe_upper + _RANGE_SLACK
        self.kinematics = kinematics
        self.count = 0

    def problem(self, q: FloatArray) -> str:
        self.count += 1
        inside = (q >= self.lower) & (q <= self.upper)  # NaN: outside
        if not inside.all():
            names = ", ".join(f"joint{j + 1}" for j in np.flatnonzero(~inside))
            return f"leaves the safe range (vendor limits less the margin) at {names}"
        hits = self.kinematics.keep_out_hits(q)
        if hits:
            return f"puts {hits[0].point} into keep-out box {hits[0].box}"
        return ""


def raised_cosine(u: FloatArray) -> FloatArray:
    out: FloatArray = 0.5 - 0.5 * np.cos(np.pi * u)
    return out


def joint_line(
    start: FloatArray, goal: FloatArray, steps: int, ease: Callable[[FloatArray], FloatArray]
) -> FloatArray:
    """(steps, 6) waypoints from ``start`` (excluded) to ``goal`` (the last row, exactly), at
    ``ease(k / steps)`` of the way for k = 1..steps."""
    u = np.arange(1, steps + 1, dtype=np.float64) / steps
    joints: FloatArray = start + ease(u)[:, None] * (goal - start)
    joints[-1] = goal
    return joints


def plan_return(
    start: npt.ArrayLike,
    waiting_q: npt.ArrayLike,
    profile: ArmProfile,
    kinematics: PiperKinematics,
    *,
    speed_fraction: float = 0.4,
) -> npt.NDArray[np.float32]:
    """(N, 7) waypoints at the action rate, from ``start`` (7: joints rad, gripper m) to the
    waiting pose (6 joints); row 0 is the first step after ``start``."""
    if not 0.0 < speed_fraction <= 1.0:
        raise ValueError("speed_fraction must be in (0, 1]")
    s = np.asarray(start, dtype=np.float64).reshape(-1)
    goal = np.asarray(waiting_q, dtype=np.float64).reshape(-1)
    if s.shape != (N_JOINTS + 1,) or goal.shape != (N_JOINTS,):
        raise ValueError(
            f"start needs 7 values and the waiting pose 6; got {s.shape}, {goal.shape}"
        )
    if not (np.isfinite(s).all() and np.isfinite(goal).all()):
        raise ReturnMotionError("the return motion got a non-finite pose")
    check = PoseCheck(profile, kinematics)
    why = check.problem(goal)
    if why:
        raise ReturnMotionError(f"the waiting pose {goal.round(3).tolist()} {why}")
    # The raised cosine peaks at pi/2 times the mean speed: keep that peak under the limit.
    speed = np.asarray(profile.limits.velocity, dtype=np.float64) * speed_fraction
    distance = np.abs(goal - s[:N_JOINTS])
    duration = float(np.max(distance / speed)) * math.pi / 2
    steps = max(1, math.ceil(duration * profile.rates.action_hz))
    joints = joint_line(s[:N_JOINTS], goal, steps, raised_cosine)
    gripper = kinematics.limits.clamp_gripper(float(s[N_JOINTS]))
    for k, q in enumerate(joints):
        why = check.problem(q)
        if why:
            raise ReturnMotionError(f"waypoint {k + 1}/{steps} of the return {why}")
    path = np.concatenate([joints, np.full((steps, 1), gripper)], axis=1)
    return path.astype(np.float32)
