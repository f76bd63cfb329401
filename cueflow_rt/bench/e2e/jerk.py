"""The plan the arm executed, step by step, rebuilt from the accepted chunks, and its joint jerk
where one chunk hands over to the next.

The bridge's queue replaces: a chunk stamped ``k_obs`` and accepted after ``delay`` consumed
steps owns the steps from ``k_obs + delay`` on, and every step before that keeps the plan it had
(those steps have run or are running). :class:`ExecutedPlan` mirrors that rule on the chunks the
producer pushed, so the sequence it rebuilds is the 15 Hz action sequence the tick interpolated.
A step with nothing planned (an underrun) holds the last action, as the queue does.

Jerk is the third difference of that sequence over the action period cubed (rad/s³, joints 1-6;
the gripper is in metres and left out). A chunk boundary is the first step a newly accepted
chunk owns; its jerk is the largest of the three third differences whose four steps straddle it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

JOINTS = 6  # the arm's revolute joints; the gripper's axis is a length


@dataclass
class ExecutedPlan:
    """Per step, the action the plan held for it when it ran; the boundaries between chunks."""

    planned: dict[int, npt.NDArray[np.float32]] = field(default_factory=dict)
    boundaries: list[int] = field(default_factory=list)

    def accept(self, k_obs: int, delay_steps: int, rows: npt.NDArray[np.float32]) -> None:
        """An accepted chunk: rows ``delay_steps..`` are the plan from ``k_obs + delay_steps``
        on, and nothing of the old plan after that step is kept."""
        start = k_obs + delay_steps
        if delay_steps >= rows.shape[0]:
            return  # expired: the queue keeps the old plan
        for step in [k for k in self.planned if k >= start]:
            del self.planned[step]
        for row in range(delay_steps, rows.shape[0]):
            self.planned[k_obs + row] = np.asarray(rows[row], dtype=np.float32)
        self.boundaries.append(start)

    def executed(self, first: int, end: int) -> npt.NDArray[np.float64] | None:
        """Steps ``first..end - 1`` as run ((n, 7)): a step with nothing planned holds the one
        before it. None when nothing was planned at or before ``first``."""
        known = [k for k in self.planned if k <= first]
        if not known:
            return None
        last = self.planned[max(known)]
        out = np.empty((end - first, last.shape[0]))
        for i, step in enumerate(range(first, end)):
            last = self.planned.get(step, last)
            out[i] = last
        return out

    def boundary_jerk(self, end_step: int, period_s: float) -> list[float]:
        """Per boundary with three steps before it and two after it run before ``end_step``:
        the largest joint jerk (rad/s³) across it."""
        out = []
        for b in sorted(set(self.boundaries)):
            if b + 2 >= end_step:
                continue
            window = self.executed(b - 3, b + 3)  # a[b-3] .. a[b+2]
            if window is not None:
                out.append(_max_jerk(window, period_s))
        return out

    def interior_jerk(self, end_step: int, period_s: float) -> float:
        """The largest joint jerk over every window that straddles no boundary (for scale)."""
        if not self.planned:
            return math.nan
        first, bounds = min(self.planned), set(self.boundaries)
        seq = self.executed(first, min(end_step, max(self.planned) + 1))
        if seq is None or seq.shape[0] < 4:
            return math.nan
        best = math.nan
        for k in range(2, seq.shape[0] - 1):  # the window a[k-2] .. a[k+1]
            if not bounds & {first + k - 1, first + k, first + k + 1}:
                value = _max_jerk(seq[k - 2 : k + 2], period_s)
                best = value if math.isnan(best) else max(best, value)
        return best


def _max_jerk(window: npt.NDArray[np.float64], period_s: float) -> float:
    """The largest |third difference| / T³ over a window of at least four steps, joints 1-6."""
    third = np.diff(window[:, :JOINTS], n=3, axis=0)
    return float(np.abs(third).max() / period_s**3)
