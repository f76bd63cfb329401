"""A stalled server against the real arm bridge and the PiPER emulator in lockstep on a virtual
bus (tests/deploy_fakes.Lockstep: one fake clock, one 5 ms step for both): the stall guard holds
the arm before the bridge's own command timeout, the arm stops within that timeout, a chunk
computed before the stall is refused afterwards, and fresh chunks resume the motion without a
jump. Everything is counted in ticks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from deploy_fakes import Lockstep
from test_bridge import chunk_toward, count, fast_profile, motion_of

from cueflow_rt.arm.bridge import ArmBridge, BridgeState, Motion
from cueflow_rt.arm.safety import Fault
from cueflow_rt.bridge.policy_link import StallGuard

JOINT_LSB = np.pi / 180_000.0
GOAL = np.array([0.35, 0.8, -0.7, 0.3, -0.3, 0.4, 0.03])  # clear of every keep-out box
EVERY = 13  # ticks between chunks: a 15 Hz policy


@dataclass
class Trace:
    sent: list[np.ndarray] = field(default_factory=list)
    held: list[bool] = field(default_factory=list)
    no_fresh: list[bool] = field(default_factory=list)
    accepted_at: list[int] = field(default_factory=list)  # tick indices of accepted chunks


def run_ticks(rig: Lockstep, guard: StallGuard, trace: Trace, ticks: int, *, serving: bool) -> None:
    bridge = rig.bridge
    for _ in range(ticks):
        n = len(trace.sent)
        if serving and n % EVERY == 0:
            assert bridge.queue is not None
            chunk = chunk_toward(bridge.queue.hold_target, GOAL, 30)
            if bridge.push_chunk(chunk, bridge.queue.next_step).accepted:
                guard.fresh(bridge.clock())
                trace.accepted_at.append(n)
        result = rig.step()
        trace.held.append(guard.update(bridge.clock()))
        trace.sent.append(np.full(7, np.nan) if result.sent is None else result.sent)
        trace.no_fresh.append(Fault.NO_FRESH_CHUNK in result.faults)


def state_of(bridge: ArmBridge) -> BridgeState:
    return bridge.state


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_stall_holds_then_stops_within_the_command_timeout_and_resumes_without_a_jump() -> None:
    profile = fast_profile(command_timeout_s=0.5)
    rig = Lockstep(profile)
    try:
        rig.start()
        rig.lock()
        bridge = rig.bridge
        assert bridge.queue is not None
        guard = StallGuard(bridge, 0.15, bridge.clock())
        trace = Trace()
        run_ticks(rig, guard, trace, 100, serving=True)  # 0.5 s tracking toward the goal
        assert motion_of(bridge) is Motion.TRACKING and not any(trace.held)
        # An observation captured now whose reply will only arrive after the stall.
        stale_k = bridge.queue.next_step
        stale_chunk = chunk_toward(bridge.queue.hold_target, GOAL + 0.2, 30)
        stall_tick = len(trace.sent)
        run_ticks(rig, guard, trace, 160, serving=False)  # the server stalls for 0.8 s
        assert guard.stalls == 1 and motion_of(bridge) is Motion.HOLDING
        assert state_of(bridge) is BridgeState.ACTIVE  # a hold, powered: no e-stop

        first_held = trace.held.index(True)
        last_fresh = trace.accepted_at[-1]
        assert first_held - last_fresh == pytest.approx(0.15 * 200, abs=2)
        assert not trace.no_fresh[first_held]  # the guard held before the bridge's backstop
        commands = np.array(trace.sent)[:, :6]
        steps = np.abs(np.diff(commands, axis=0)).max(axis=1)
        moving = np.flatnonzero(steps > JOINT_LSB)
        stopped_tick = int(moving[-1]) + 2
        assert stall_tick < stopped_tick < len(trace.sent)  # it was moving into the stall
        timeout_ticks = profile.safety.command_timeout_s * profile.rates.command_hz
        assert stopped_tick - last_fresh <= timeout_ticks  # stopped within the command timeout

        # The reply from before the stall arrives now: the queue refuses it (flushed since).
        assert bridge.push_chunk(stale_chunk, stale_k).status == "rejected_older"
        held_pose = commands[-1].copy()
        resume_tick = len(trace.sent)
        run_ticks(rig, guard, trace, 120, serving=True)  # fresh chunks again
        assert motion_of(bridge) is Motion.TRACKING and not trace.held[-1]
        commands = np.array(trace.sent)[:, :6]
        assert np.abs(commands[-1] - held_pose).max() > 0.01  # it moved on
        # Never a jump: every tick's change within the smoothing's speed limit.
        vmax = np.asarray(profile.limits.velocity) * profile.rates.command_dt
        deltas = np.abs(np.diff(commands, axis=0))
        assert np.all(deltas <= vmax * 1.02 + 2 * JOINT_LSB)
        assert np.abs(commands[resume_tick] - held_pose).max() <= vmax.max() + 2 * JOINT_LSB
        frames = rig.frames()
        assert count(frames, 0x150) == 0 and count(frames, 0x471, action="disable") == 0
    finally:
        rig.close()


def serve_every(rig: Lockstep, trace: Trace, ticks: int, every: int, *, due_s: float | None,
                stop_after: int | None = None) -> None:  # fmt: skip
    """A producer that pushes a chunk every ``every`` ticks (``stop_after`` chunks at most),
    announcing its next one ``due_s`` after each push (None: announcing nothing)."""
    bridge = rig.bridge
    for _ in range(ticks):
        n = len(trace.sent)
        pushed = len(trace.accepted_at)
        if n % every == 0 and (stop_after is None or pushed < stop_after):
            assert bridge.queue is not None
            chunk = chunk_toward(bridge.queue.hold_target, GOAL, 30)
            due = None if due_s is None else bridge.clock() + due_s
            if bridge.push_chunk(chunk, bridge.queue.next_step, next_due=due).accepted:
                trace.accepted_at.append(n)
        result = rig.step()
        trace.sent.append(np.full(7, np.nan) if result.sent is None else result.sent)
        trace.no_fresh.append(Fault.NO_FRESH_CHUNK in result.faults)


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_the_command_timeout_counts_from_the_producers_next_due_chunk() -> None:
    """A client that executes 8 steps of each chunk (a push every 107 ticks, 0.53 s) against a
    0.3 s command timeout: a fault every gap unless it announces its next chunk; announced, the
    backstop fires 0.3 s after the announced time, and never later than 0.3 s past the end of the
    plan it was given (a far-off announcement is capped there)."""
    profile = fast_profile(command_timeout_s=0.3)
    timeout_ticks = round(0.3 * profile.rates.command_hz)
    every = round(8 / profile.rates.action_hz * profile.rates.command_hz)  # 107 ticks
    for due_s, faults_expected in ((None, True), (8 / 15, False)):
        rig = Lockstep(profile)
        try:
            rig.start()
            rig.lock()
            trace = Trace()
            serve_every(rig, trace, 4 * every, every, due_s=due_s)
            assert any(trace.no_fresh) is faults_expected, due_s
        finally:
            rig.close()
    # Announced, then silent: the backstop fires the timeout after the announced time.
    rig = Lockstep(profile)
    try:
        rig.start()
        rig.lock()
        trace = Trace()
        serve_every(rig, trace, 3 * every, every, due_s=8 / 15, stop_after=1)
        first_fault = trace.no_fresh.index(True)
        assert first_fault == pytest.approx(every + timeout_ticks, abs=2)
        # An announcement far past the plan's end (30 steps: 2 s) is capped at that end.
        trace = Trace()
        assert rig.bridge.queue is not None
        start = len(trace.sent)
        serve_every(rig, trace, 600, 10**6, due_s=60.0, stop_after=1)
        plan_ticks = round(30 / profile.rates.action_hz * profile.rates.command_hz)
        assert trace.no_fresh.index(False) == start  # fresh again after the push
        # The plan's first step is the next action step: up to one step (13 ticks) from now.
        fault = trace.no_fresh.index(True)
        assert plan_ticks + timeout_ticks <= fault <= plan_ticks + timeout_ticks + 14
    finally:
        rig.close()
