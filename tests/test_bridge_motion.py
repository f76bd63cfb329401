"""The bridge tracking chunks on the emulated arm, in lockstep (``FaultLockstep`` of
test_bridge_faults.py: one fake clock, one 5 ms step for bridge and emulator), so that how far
the arm has moved after N ticks does not depend on how busy the machine is. Lifecycle calls that
wait on the arm's replies (``activate``, ``disable``) run in real time between ``thaw`` and ``lock``."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from test_bridge import chunk_toward, count, fast_profile, joint_commands
from test_bridge_faults import FaultLockstep, locked

from cueflow_rt.arm.bridge import TickResult
from cueflow_rt.arm.errors import NotAtRestError


@pytest.fixture
def rig() -> Iterator[FaultLockstep]:
    yield from locked(fast_profile())


def replan_at_15_hz(rig: FaultLockstep, plan: np.ndarray, k0: int, res: TickResult) -> None:
    """A policy at 15 Hz (every 13th tick): the rest of its plan with fresh stamps, then the
    plan's end held."""
    queue = rig.bridge.queue
    assert queue is not None
    k = queue.next_step
    if res.sent is not None and rig.bridge.timer.ticks % 13 == 0:
        rig.bridge.push_chunk(plan[min(k - k0, len(plan) - 1) :], k)


def test_tracks_chunks_within_the_step_clamp_and_reactivates_without_a_jump(
    rig: FaultLockstep,
) -> None:
    bridge = rig.bridge
    start = np.array([*rig.measured(), 0.0])
    goal = np.array([0.4, 0.7, -0.6, 0.3, -0.2, 0.5, 0.04])
    plan = chunk_toward(start, goal, 45)  # 3 s at 15 Hz
    k0 = bridge.queue.next_step if bridge.queue else 0
    for _ in range(700):  # 3.5 s of ticks
        replan_at_15_hz(rig, plan, k0, rig.step())
    np.testing.assert_allclose(rig.measured(), goal[:6], atol=0.02)
    commands = joint_commands(rig.frames())
    steps = np.abs(np.diff(np.array([q for _, q in commands]), axis=0))
    assert steps.max() < 0.02  # Ruckig: 1-1.5 rad/s at most, 5-7.5 mrad per tick

    bridge.deactivate()
    q_hold = rig.measured()
    n_before = len(joint_commands(rig.frames()))
    rig.thaw()  # the enable waits on the arm's replies: in real time
    bridge.activate()
    rig.lock()
    rig.steps(10)
    after = joint_commands(rig.frames())[n_before:]
    assert after  # the reactivated bridge commands the arm again
    for _, q in after:
        np.testing.assert_allclose(q, q_hold, atol=0.003)


def test_disable_is_refused_away_from_rest_and_allowed_at_rest(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    start = np.array([*rig.measured(), 0.0])
    away = np.array([0.3, 0.6, -0.5, 0.0, 0.0, 0.0, 0.0])
    plan = chunk_toward(start, away, 20)
    k0 = bridge.queue.next_step if bridge.queue else 0
    for _ in range(300):  # 1.5 s of ticks
        replan_at_15_hz(rig, plan, k0, rig.step())
    bridge.deactivate()
    with pytest.raises(NotAtRestError):
        bridge.disable()
    assert count(rig.frames(), 0x471, action="disable") == 0
    rig.emulator.move_by_hand(rig.profile.safety.rest_pose)  # the operator folds the arm
    rig.steps(10)  # feedback from the new pose
    rig.thaw()  # the disable waits on the arm's reply: in real time
    bridge.disable()
    assert count(rig.frames(), 0x471, motor=7, action="disable") == 1
    assert not any(bridge.link.state().enabled)
