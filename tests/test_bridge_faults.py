"""Every fault of issue 3 against the emulator on the bus, asserting on the frames on the bus.

Tiers under test (profile defaults): hold while powered for no fresh chunk, a rejected target
and a transient send error; damped e-stop (0x150 = 01) for silent feedback, repeated send
failures, bus-off and an arm-reported collision or error; hold then e-stop for an exception in
user code and SIGTERM. In every case: no disable (0x471 .. 01), no reset (0x150 = 02) away from
rest, and the gripper keeps its grip.

Timing is asserted as counts of ticks on the bus (200 Hz: 20 command sets = 100 ms), never as
wall-clock durations.
"""

from __future__ import annotations

import math
import os
import signal
import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from test_bridge import (
    BUS_KINDS,
    Rig,
    choose_bus,
    chunk_toward,
    close_rig,
    count,
    decode,
    fast_profile,
    idle,
    joint_commands,
    make_rig,
    measured,
    motion_of,
    run_ticks,
    state_of,
)

from cueflow_rt import _rust as r
from cueflow_rt.arm.bridge import ArmBridge, BridgeState, Motion, TickResult
from cueflow_rt.arm.errors import BusOffError, CanSendError, NotAtRestError, SafetyStopError
from cueflow_rt.arm.fields import number, numbers
from cueflow_rt.arm.safety import Fault
from cueflow_rt.config import ArmProfile

GOAL = np.array([0.35, 0.8, -0.7, 0.3, -0.3, 0.4, 0.03])
AWAY = [0.5, 1.0, -0.8, 0.3, -0.3, 0.4]  # far from the rest pose
KEEP_OUT_Q = np.array([0.0, 0.04, -0.04, 0.0, 1.18, 0.0, 0.0])  # wrist folded into the base


@pytest.fixture(params=BUS_KINDS)
def bus_kind(request: pytest.FixtureRequest) -> str:
    return choose_bus(request)


@pytest.fixture
def rig(bus_kind: str) -> Iterator[Rig]:
    rig = make_rig(bus_kind, fast_profile())
    try:
        rig.ready()
        yield rig
    finally:
        close_rig(rig)


def policy(
    bridge: ArmBridge, goal: np.ndarray, every: int = 13, steps: int = 30
) -> Callable[[TickResult], None]:
    """A 15 Hz policy: every ``every`` ticks a fresh chunk from the current plan toward goal,
    reaching it in ``steps`` action steps."""

    def on_tick(res: TickResult) -> None:
        assert bridge.queue is not None
        if bridge.timer.ticks % every == 0:
            chunk = chunk_toward(bridge.queue.hold_target, goal, steps)
            bridge.push_chunk(chunk, bridge.queue.next_step)

    return on_tick


def no_power_cut(frames: list[tuple[float, int, bytes]]) -> None:
    """Nothing dropped the arm: no disable and no reset."""
    assert count(frames, 0x471, action="disable") == 0
    assert count(frames, 0x150, estop="resume") == 0


def gripper_commands(frames: list[tuple[float, int, bytes]]) -> list[r.Frame]:
    return [decode(i, d) for _, i, d in frames if i == 0x159]


def last_feedback_index(frames: list[tuple[float, int, bytes]], before: int) -> int:
    return max(k for k, (_, i, _) in enumerate(frames[:before]) if i in (0x2A5, 0x2A6, 0x2A7))


def estop_index(frames: list[tuple[float, int, bytes]]) -> int:
    return next(k for k, (_, i, d) in enumerate(frames) if i == 0x150 and d[0] == 0x01)


def command_sets_between(frames: list[tuple[float, int, bytes]], a: int, b: int) -> int:
    return sum(1 for _, i, _ in frames[a:b] if i == 0x157)


# --- hold tier --------------------------------------------------------------------------------


def brake_ticks(profile: ArmProfile) -> int:
    """Ticks a brake takes at most, from any state within the smoothing limits: ramping a full
    acceleration down (a/j), then the jerk-limited stop from full speed (v/a + a/j)."""
    lim, g = profile.limits, profile.gripper
    dofs = [*zip(lim.velocity, lim.acceleration, lim.jerk, strict=True)]
    dofs.append((g.velocity, g.acceleration, g.jerk))
    worst = max(v / a + 2 * a / j for v, a, j in dofs)
    return math.ceil(worst / profile.rates.command_dt)


def test_no_fresh_chunk_decelerates_and_holds_then_resumes(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.6, on_tick=policy(bridge, GOAL))  # moving toward GOAL
    assert motion_of(bridge) is Motion.TRACKING
    # The policy stalls: past the 0.3 s command timeout the bridge brakes, and after at most
    # brake_ticks ticks of braking it holds still. Tick until 20 ticks past that bound.
    holding = 0
    limit = bridge.timer.ticks + 4000  # a hold that never comes fails below, not by hanging

    def count_holding(res: TickResult) -> None:
        nonlocal holding
        holding += res.motion is Motion.HOLDING

    bound = brake_ticks(rig.profile) + 20
    bridge.run(on_tick=count_holding, until=lambda: holding >= bound or bridge.timer.ticks >= limit)
    assert holding >= bound
    assert motion_of(bridge) is Motion.HOLDING and Fault.NO_FRESH_CHUNK in bridge.faults
    frames = rig.frames()
    commands = np.array([q for _, q in joint_commands(frames)])
    steps = np.abs(np.diff(commands, axis=0)).max(axis=1)
    assert steps[-20:].max() == 0.0  # holding: the same command, still sent every tick
    assert steps.max() < 0.02  # and it got there by braking, not by a jump
    assert count(frames, 0x150) == 0 and bridge.state is BridgeState.ACTIVE
    no_power_cut(frames)
    held = commands[-1]
    run_ticks(bridge, 100, policy(bridge, GOAL))  # fresh chunks again: it moves on
    assert motion_of(bridge) is Motion.TRACKING
    later = np.array([q for _, q in joint_commands(rig.frames())])[-1]
    assert np.abs(later - held).max() > 0.02


def test_non_finite_and_over_limit_targets_never_reach_the_bus(rig: Rig) -> None:
    bridge = rig.bridge
    assert bridge.queue is not None
    bad = np.tile(GOAL, (30, 1)).astype(np.float32)
    bad[5, 2] = np.nan
    with pytest.raises(r.NonFiniteError):
        bridge.push_chunk(bad, bridge.queue.next_step)
    wild = np.tile([4.0, 4.0, 2.0, -3.0, 3.0, 9.0, 1.0], (30, 1)).astype(np.float32)
    bridge.push_chunk(wild, bridge.queue.next_step)
    start = np.asarray(bridge.queue.hold_target[:6], dtype=np.float64)  # the activation pose
    bridge.run(1.0)
    frames = rig.frames()
    lower, upper = rig.profile.limits.safe_lower, rig.profile.limits.safe_upper
    qs = np.array([q for _, q in joint_commands(frames)])
    assert np.all(np.isfinite(qs))
    # Inside the safe limits, except where the arm was activated in the margin (the limp arm's
    # joint2/joint3 sink onto their stops before the enable): from there it is only led inward,
    # and a joint inside the safe limits never leaves them again.
    assert np.all(qs >= np.minimum(lower, start) - 1e-5), (start, qs)
    assert np.all(qs <= np.maximum(upper, start) + 1e-5), (start, qs)
    outside = (qs < lower - 1e-5) | (qs > upper + 1e-5)
    assert not np.any(outside[1:] & ~outside[:-1])
    widths = [number(f, "stroke_m") for f in gripper_commands(frames)]
    assert max(widths) <= rig.profile.gripper.width_max + 1e-6


def test_a_target_in_a_keep_out_box_holds_and_never_reaches_the_bus(rig: Rig) -> None:
    bridge = rig.bridge
    assert bridge.queue is not None
    start = bridge.queue.hold_target
    bridge.push_chunk(chunk_toward(start, KEEP_OUT_Q, 20), bridge.queue.next_step)
    results: list[TickResult] = []
    bridge.run(1.2, on_tick=results.append)
    assert any(Fault.TARGET_REJECTED in res.faults for res in results)
    assert bridge.state is BridgeState.ACTIVE  # a hold, not an e-stop
    frames = rig.frames()
    kin = bridge.kinematics
    commands = joint_commands(frames)
    assert commands and all(not kin.keep_out_hits(q) for _, q in commands)
    assert count(frames, 0x150) == 0
    no_power_cut(frames)


def test_over_limit_reported_by_the_arm_holds_and_clears(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    rig.emulator.report_over_limit([2])
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    assert Fault.TARGET_REJECTED in bridge.faults and motion_of(bridge) is Motion.HOLDING
    rig.emulator.clear_reported_faults()
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    assert motion_of(bridge) is Motion.TRACKING and bridge.state is BridgeState.ACTIVE
    frames = rig.frames()
    assert count(frames, 0x150) == 0
    no_power_cut(frames)


def test_step_clamp_against_feedback_is_the_last_check(bus_kind: str) -> None:
    rig = make_rig(bus_kind, fast_profile())
    try:
        # Feedback 120 ms late from the start (a gap that size mid-run would be a stale-feedback
        # e-stop): the arm looks behind its commands, so the clamp must bite.
        rig.emulator.faults.feedback_delay_s = 0.12
        rig.ready()
        _check_step_clamp(rig)
    finally:
        close_rig(rig)


def _check_step_clamp(rig: Rig) -> None:
    bridge = rig.bridge
    results: list[TickResult] = []

    fast = policy(bridge, GOAL, steps=4)  # targets far ahead: Ruckig at its speed limit

    def on_tick(res: TickResult) -> None:
        results.append(res)
        fast(res)

    bridge.run(1.5, on_tick=on_tick)
    assert any(res.step_clamped for res in results)
    frames = rig.frames()
    clamp = np.asarray(rig.profile.safety.step_clamp_joint)
    latest: dict[int, tuple[float, float]] = {}
    parts: dict[int, tuple[float, ...]] = {}
    checked = 0
    # Replay the bus in order: every command set against the joint feedback before it. The
    # bridge drains at the start of its tick, so feedback that lands during the tick is newer
    # than what it saw: allow one tick of motion at the speed limit.
    slack = 1.5 * rig.profile.rates.command_dt + 1e-5
    for _, can_id, data in frames:
        if can_id in (0x2A5, 0x2A6, 0x2A7):
            pair = numbers(decode(can_id, data), "q_rad")
            latest[can_id] = (pair[0], pair[1])
        elif 0x155 <= can_id <= 0x157:
            parts[can_id] = numbers(decode(can_id, data), "q_rad")
            if can_id == 0x157 and len(parts) == 3 and len(latest) == 3:
                cmd = np.array([v for i in (0x155, 0x156, 0x157) for v in parts[i]])
                fb = np.array([v for i in (0x2A5, 0x2A6, 0x2A7) for v in latest[i]])
                assert np.all(np.abs(cmd - fb) <= clamp + slack), (cmd, fb)
                checked += 1
                parts = {}
    assert checked > 100


def test_lost_feedback_frames_are_tolerated(rig: Rig) -> None:
    """30 % of feedback frames lost at random: the joints still arrive well within the stale
    timeout (a 10-tick gap has odds of 0.3^10), so the arm keeps tracking, no e-stop."""
    bridge = rig.bridge
    rig.emulator.faults.drop_probability = 0.3
    bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert bridge.state is BridgeState.ACTIVE and Fault.FEEDBACK_STALE not in bridge.faults
    assert rig.emulator.counters.feedback_dropped > 500
    assert count(rig.frames(), 0x150) == 0


# --- e-stop tier ------------------------------------------------------------------------------


@pytest.fixture
def rig_50ms(bus_kind: str) -> Iterator[Rig]:
    """The real feedback timeout, 50 ms."""
    rig = make_rig(bus_kind, fast_profile(feedback_stale_timeout_s=0.05))
    try:
        rig.ready()
        yield rig
    finally:
        close_rig(rig)


@pytest.mark.parametrize("what", ["all", "joints_only"])
def test_silent_feedback_estops_within_100_ms(rig_50ms: Rig, what: str) -> None:
    rig = rig_50ms
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    if what == "all":
        rig.emulator.faults.silent = True
    else:  # status frames keep coming: the joints themselves must be watched
        rig.emulator.faults.silent_ids = frozenset({0x2A5, 0x2A6, 0x2A7})
    with pytest.raises(SafetyStopError) as err:
        bridge.run(2.0, on_tick=policy(bridge, GOAL))
    assert err.value.fault is Fault.FEEDBACK_STALE and bridge.stop_fault is Fault.FEEDBACK_STALE
    frames = rig.frames()
    stop = estop_index(frames)
    silence = last_feedback_index(frames, stop)
    # From the last joint frame to the e-stop: at most 20 command ticks (100 ms at 200 Hz).
    assert command_sets_between(frames, silence, stop) <= 20
    assert not any(i == 0x157 for _, i, _ in frames[stop:])  # nothing commanded after it
    no_power_cut(frames)


def test_collision_reported_by_the_arm_estops(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    rig.emulator.inject_collision()
    with pytest.raises(SafetyStopError) as err:
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert err.value.fault is Fault.ARM_COLLISION
    frames = rig.frames()
    assert count(frames, 0x150, estop="quick_stop") >= 1
    no_power_cut(frames)


def test_joint_comm_error_reported_by_the_arm_estops(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.2, on_tick=policy(bridge, GOAL))
    rig.emulator.report_comm_error([3])
    with pytest.raises(SafetyStopError) as err:
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert err.value.fault is Fault.ARM_ERROR
    assert count(rig.frames(), 0x150, estop="quick_stop") >= 1


def test_transient_send_errors_hold_then_recover_without_an_estop(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    before = rig.faulty.sent
    rig.faulty.fail_sends(2, buffer_full=True)
    results: list[TickResult] = []

    def on_tick(res: TickResult) -> None:
        results.append(res)
        policy(bridge, GOAL)(res)

    bridge.run(0.5, on_tick=on_tick)
    assert results[0].sent is None and Fault.SEND_ERROR in results[1].faults
    assert results[-1].sent is not None and results[-1].motion is Motion.TRACKING
    assert isinstance(bridge.last_error, CanSendError)  # a typed error to look at
    assert rig.faulty.sent > before and bridge.state is BridgeState.ACTIVE
    assert count(rig.frames(), 0x150) == 0


def test_repeated_send_failures_estop(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.2, on_tick=policy(bridge, GOAL))
    limit = rig.profile.safety.max_consecutive_send_failures
    rig.faulty.fail_sends(limit + 2)  # the first e-stop attempts fail as well
    with pytest.raises(CanSendError) as err:
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert not isinstance(err.value, BusOffError)
    assert bridge.stop_fault is Fault.REPEATED_SEND_FAILURES
    frames = rig.frames()
    assert count(frames, 0x150, estop="quick_stop") >= 1  # it got through once the bus took it
    no_power_cut(frames)


def test_bus_off_estops_and_recovers_through_rest(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    sent_before = rig.faulty.sent
    rig.faulty.bus_off()
    with pytest.raises(BusOffError):
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert rig.faulty.sent == sent_before  # nothing left while the bus was off
    with pytest.raises(BusOffError):
        bridge.recover()  # the bus first
    rig.faulty.recover()  # the kernel's restart-ms brings the controller back
    idle(bridge, 0.1)  # the tick resends the e-stop, now that the bus takes it
    frames = rig.frames()
    assert count(frames, 0x150, estop="quick_stop") >= 1
    no_power_cut(frames)
    # Recovery only from rest, by an explicit call: the reset drops the arm.
    rig.emulator.move_by_hand(AWAY)
    idle(bridge, 0.05)
    with pytest.raises(NotAtRestError):
        bridge.recover()
    assert count(rig.frames(), 0x150, estop="resume") == 0
    rig.emulator.move_by_hand(rig.profile.safety.rest_pose)
    idle(bridge, 0.05)
    bridge.recover()
    assert state_of(bridge) is BridgeState.INACTIVE
    assert count(rig.frames(), 0x150, estop="resume") == 1
    bridge.activate()  # and it runs again, holding the rest pose
    bridge.run(0.1)
    assert state_of(bridge) is BridgeState.ACTIVE and not bridge.faults
    np.testing.assert_allclose(measured(rig), rig.profile.safety.rest_pose, atol=0.08)


# --- hold then e-stop tier ---------------------------------------------------------------------


def _grip_then(rig: Rig) -> tuple[float, int]:
    """Close the gripper on an object, moving; return the width commanded and a bus index."""
    bridge = rig.bridge
    rig.emulator.dynamics.object_width = 0.02
    grasp = GOAL.copy()
    grasp[6] = 0.0  # close on it
    bridge.run(0.8, on_tick=policy(bridge, grasp))
    frames = rig.frames()
    return number(gripper_commands(frames)[-1], "stroke_m"), len(frames)


def _held_then_stopped(rig: Rig, mark: int) -> None:
    frames = rig.frames()
    stop = estop_index(frames[mark:]) + mark
    after = frames[mark:stop]
    commands = np.array([q for _, q in joint_commands(after)])
    hold_ticks = int(rig.profile.safety.hold_then_estop_s * rig.profile.rates.command_hz)
    assert len(commands) >= hold_ticks // 2  # it held, powered, before the e-stop
    assert np.abs(np.diff(commands, axis=0)).max() < 0.02  # decelerating, no jump
    grips = gripper_commands(after)
    assert all(f["enable"] == "enable" for f in grips)  # the gripper keeps its grip
    assert max(number(f, "stroke_m") for f in grips) <= 0.02  # never opened past the object
    no_power_cut(frames)


def test_exception_in_user_code_holds_then_estops_and_reraises(rig: Rig) -> None:
    bridge = rig.bridge
    _, mark = _grip_then(rig)
    calls = 0

    def buggy(res: TickResult) -> None:
        nonlocal calls
        calls += 1
        if calls == 3:
            raise ZeroDivisionError("a bug in user code")
        policy(bridge, GOAL)(res)

    with pytest.raises(ZeroDivisionError):
        bridge.run(3.0, on_tick=buggy)
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.USER_EXCEPTION
    _held_then_stopped(rig, mark)


def test_exception_in_a_with_block_holds_then_estops(rig: Rig) -> None:
    bridge = rig.bridge
    _, mark = _grip_then(rig)
    with pytest.raises(KeyError), bridge:
        for _ in range(5):
            bridge.tick()
        raise KeyError("user code driving ticks itself")
    assert state_of(bridge) is BridgeState.ESTOPPED
    _held_then_stopped(rig, mark)


@pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(), reason="signals need main"
)
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_hold_then_estop(rig: Rig, signum: int) -> None:
    bridge = rig.bridge
    _, mark = _grip_then(rig)
    timer = threading.Timer(0.1, os.kill, (os.getpid(), signum))
    timer.start()
    bridge.run(5.0, on_tick=policy(bridge, GOAL))  # returns after the stop: no error
    timer.join()
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    _held_then_stopped(rig, mark)
    assert signal.getsignal(signum) is not None  # the previous handler is back


def test_recovery_is_refused_away_from_rest(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.run(0.8, on_tick=policy(bridge, GOAL))
    bridge.estop()
    idle(bridge, 0.05)
    assert count(rig.frames(), 0x150, estop="quick_stop") >= 1
    rig.emulator.move_by_hand(AWAY)  # wherever the damped descent left it: not folded
    idle(bridge, 0.05)
    with pytest.raises(NotAtRestError):
        bridge.recover()
    assert count(rig.frames(), 0x150, estop="resume") == 0
    assert math.isfinite(float(measured(rig)[1]))
