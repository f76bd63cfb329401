"""The executed plan the end-to-end benchmark rebuilds from accepted chunks (the queue's replace
rule, holds on underruns) and the joint jerk it reads at chunk boundaries, on constructed cases
whose jerk is known by hand."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt._rust import ChunkQueue
from cueflow_rt.bench.e2e.jerk import ExecutedPlan

T = 0.5  # a period whose cube is exact: 1 / T^3 = 8


def ramp(start: float, n: int, slope: float = 1.0) -> npt.NDArray[np.float32]:
    """n rows, joint 1 a straight line (no jerk inside), the other axes 0."""
    out = np.zeros((n, 7), np.float32)
    out[:, 0] = start + slope * np.arange(n, dtype=np.float32)
    return out


def test_the_replace_rule_matches_the_queue() -> None:
    plan, queue = ExecutedPlan(), ChunkQueue(np.zeros(7, np.float32))
    first, second = ramp(0.0, 8), ramp(100.0, 8)
    result = queue.push(first, 0)
    plan.accept(0, int(result.delay_steps), first)
    executed = [float(queue.pop().action[0]) for _ in range(2)]
    k_obs = queue.next_step  # the second observation, taken at step 2
    executed += [float(queue.pop().action[0]) for _ in range(2)]  # two steps run while out
    result = queue.push(second, k_obs)
    plan.accept(k_obs, int(result.delay_steps), second)
    executed += [float(queue.pop().action[0]) for _ in range(8)]  # past its end: an underrun
    rebuilt = plan.executed(0, 12)
    assert rebuilt is not None
    # The queue's own sequence: steps 0..3 from the first chunk, then the second's rows 2..
    # (stamped at step 2, it owns the steps from 4 on), then a hold.
    np.testing.assert_array_equal(rebuilt[:, 0], executed)
    assert executed[3:6] == [3.0, 102.0, 103.0] and executed[-1] == executed[-2] == 107.0
    assert plan.boundaries == [0, 4]


def test_an_underrun_holds_the_last_action_and_nothing_before_the_plan_is_none() -> None:
    plan = ExecutedPlan()
    plan.accept(0, 0, ramp(0.0, 3))
    held = plan.executed(0, 6)
    assert held is not None
    np.testing.assert_array_equal(held[:, 0], [0, 1, 2, 2, 2, 2])
    assert plan.executed(-1, 3) is None
    plan.accept(0, 5, ramp(9.0, 4))  # expired: every row is for a step already run
    assert plan.boundaries == [0]


def test_boundary_jerk_is_the_third_difference_across_the_handover() -> None:
    plan = ExecutedPlan()
    plan.accept(0, 0, ramp(0.0, 6))  # steps 0..5: 0, 1, 2, 3, 4, 5
    plan.accept(3, 1, ramp(10.0, 6))  # owns steps 4.. : 11, 12, 13, ...
    # Executed: 0 1 2 3 11 12 13 ...: a jump of 7 past the slope; the third differences
    # across step 4 are 7, -14, 7.
    jerks = plan.boundary_jerk(end_step=12, period_s=T)
    assert jerks == [pytest.approx(14 * 8)]  # the first boundary has no three steps before it
    assert plan.interior_jerk(12, T) == pytest.approx(0.0)  # straight lines inside chunks
    # Near the end of the run (fewer than two steps after it) a boundary is not read.
    assert plan.boundary_jerk(end_step=6, period_s=T) == []


def test_a_smooth_handover_has_the_jerk_of_its_curve_and_the_gripper_is_left_out() -> None:
    plan = ExecutedPlan()
    first = ramp(0.0, 8)
    second = ramp(4.0, 8)  # continues the first exactly from step 4
    second[:, 6] = 50.0  # a gripper jump (metres): not a joint
    plan.accept(0, 0, first)
    plan.accept(4, 0, second)
    assert plan.boundary_jerk(end_step=10, period_s=T) == [0.0]
    assert math.isnan(ExecutedPlan().interior_jerk(10, T))
