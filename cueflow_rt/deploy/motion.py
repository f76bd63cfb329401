"""The scripted return to the waiting pose at the end of a task.

A straight line in joint space from where the arm is to the waiting pose, eased (a raised cosine,
so it starts and ends at rest), at a fraction of the profile's joint speeds, one waypoint per
action step. Every waypoint is checked before anything is queued: inside the safe joint range
(the vendor limits less their margin) and clear of every keep-out box. A path that fails a check
is refused as a whole (:class:`ReturnMotionError`), never cut short or bent by hand.

The gripper keeps the opening it has at the end of the task for the whole path: it never closes,
so the return cannot pick a bag (a delivered one included), and it never opens, so a bag still
held when the time ran out is not dropped on the way.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile
from cueflow_rt.deploy.errors import ReturnMotionError

__all__ = ["plan_return"]

N_JOINTS = 6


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
    lower, upper = profile.limits.safe_lower, profile.limits.safe_upper
    if np.any(goal < lower) or np.any(goal > upper) or kinematics.keep_out_hits(goal):
        raise ReturnMotionError(f"the waiting pose {goal.round(3).tolist()} is outside the "
                                "profile's safe range or in a keep-out box")  # fmt: skip
    # The raised cosine peaks at pi/2 times the mean speed: keep that peak under the limit.
    speed = np.asarray(profile.limits.velocity, dtype=np.float64) * speed_fraction
    distance = np.abs(goal - s[:N_JOINTS])
    duration = float(np.max(distance / speed)) * math.pi / 2
    steps = max(1, math.ceil(duration * profile.rates.action_hz))
    phase = np.arange(1, steps + 1, dtype=np.float64) / steps
    ease = 0.5 - 0.5 * np.cos(np.pi * phase)
    joints = s[:N_JOINTS] + ease[:, None] * (goal - s[:N_JOINTS])
    gripper = kinematics.limits.clamp_gripper(float(s[N_JOINTS]))
    for k, q in enumerate(joints):
        outside = (q < lower - 1e-9) | (q > upper + 1e-9)
        if np.any(outside):
            names = [f"joint{j + 1}" for j in np.flatnonzero(outside)]
            raise ReturnMotionError(
                f"waypoint {k + 1}/{steps} of the return leaves the safe range at {names}"
            )
        hits = kinematics.keep_out_hits(q)
        if hits:
            raise ReturnMotionError(
                f"waypoint {k + 1}/{steps} of the return enters a keep-out box: {hits[0]}"
            )
    path = np.concatenate([joints, np.full((steps, 1), gripper)], axis=1)
    return path.astype(np.float32)
