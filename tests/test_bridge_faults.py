"""Every fault of issue 3 against the emulator on the bus, asserting on the frames on the bus.

Tiers under test (profile defaults): hold while powered for no fresh chunk, a rejected target
and a transient send error; damped e-stop (0x150 = 01) for silent feedback, repeated send
failures, bus-off and an arm-reported collision or error; hold then e-stop for an exception in
user code and SIGTERM. In every case: no disable (0x471 .. 01), no reset (0x150 = 02) away from
rest, and the gripper keeps its grip.

The bridge and the emulator run in lockstep (``FaultLockstep`` below, on
tests/deploy_fakes.Lockstep): configure and activation in real time, then one fake clock and
one 5 ms step for both, the bridge's own loops (``run``, ``fail_safe``) included. Timing is
asserted as counts of ticks (200 Hz: 20 command sets = 100 ms, the 0.3 s command timeout = 60
ticks), never as wall-clock durations, and no timeout can fire because the machine is slow:
in real time, a starved emulator thread tripped the feedback watchdog and a late tick the
command timeout, in tests about something else.

The lockstep needs python-can's in-process virtual bus (a step relies on every frame sent so
far being queued at the other ends, which a kernel bus such as vcan0 does not promise), so
these tests have no vcan0 variant; test_bridge.py runs the bridge on vcan0 where there is one.
"""

from __future__ import annotations

import math
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from bus_doubles import BusRecorder, FaultInjectingBus
from deploy_fakes import LIMP_BRAKE_NM, PATIENCE_S, Lockstep, SwitchClock
from test_bridge import (
    chunk_toward,
    count,
    decode,
    fast_profile,
    joint_commands,
    motion_of,
    run_ticks,
    state_of,
)

from cueflow_rt import _rust as r
from cueflow_rt.arm.bridge import ArmBridge, BridgeState, Motion, TickResult
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.emulator_dynamics import DynamicsParams
from cueflow_rt.arm.errors import BusOffError, CanSendError, NotAtRestError, SafetyStopError
from cueflow_rt.arm.fields import number, numbers
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.arm.safety import Fault
from cueflow_rt.config import ArmProfile

GOAL = np.array([0.35, 0.8, -0.7, 0.3, -0.3, 0.4, 0.03])
AWAY = [0.5, 1.0, -0.8, 0.3, -0.3, 0.4]  # far from the rest pose
KEEP_OUT_Q = np.array([0.0, 0.04, -0.04, 0.0, 1.18, 0.0, 0.0])  # wrist folded into the base
JOINT_LSB = np.pi / 180_000.0  # the codec's joint resolution, 0.001 deg
Frames = list[tuple[float, int, bytes]]


# --- the lockstep rig -------------------------------------------------------------------------


class ThawClock(SwitchClock):
    """A SwitchClock that can also ``thaw``: on from the frozen moment in real time again,
    without a jump (monotonic time plus the offset taken at the thaw)."""

    def __init__(self) -> None:
        super().__init__()
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset if self.fake is None else self.fake

    def freeze(self, at: float | None = None) -> None:
        self.fake = self() if at is None else at

    def thaw(self) -> None:
        assert self.fake is not None
        self.offset = self.fake - time.monotonic()
        self.fake = None


class FaultLockstep(Lockstep):
    """Lockstep for the fault tests. What it adds to deploy_fakes.Lockstep:

    * the bridge's bus is a FaultInjectingBus (``faulty``: send failures, bus-off);
    * the bridge's own loops (``run``, ``fail_safe``) are paced by the lockstep: before each of
      their ticks the clock and the emulator advance one period (``advance``) instead of a sleep
      to a real deadline, so ``run(0.6)`` is 120 ticks on any machine;
    * ``thaw`` goes back to real time (the emulator's thread again) for the lifecycle calls that
      wait on the arm's replies (``recover``, ``activate``); ``lock`` locks again.
    """

    def __init__(
        self, profile: ArmProfile, q0: list[float] | None = None, *, gripper_width: float = 0.0
    ) -> None:
        self.profile = profile
        self.clock = self.thaw_clock = ThawClock()
        channel = f"lockstep_{uuid.uuid4().hex[:10]}"
        braked = DynamicsParams(stiction=(LIMP_BRAKE_NM,) * 6)  # as Lockstep: no sag while limp
        self.emulator = PiperEmulator(
            can.Bus(interface="virtual", channel=channel),
            profile,
            q0=q0,
            gripper_width=gripper_width,
            clock=self.clock,
            params=braked,
        )
        self.faulty = FaultInjectingBus(can.Bus(interface="virtual", channel=channel))
        self.bridge_bus = self.faulty
        self.bridge = ArmBridge(
            profile,
            self.faulty,
            clock=self.clock,
            configure_timeout_s=PATIENCE_S,
            enable_timeout_s=PATIENCE_S,
        )
        self.bridge._paced = self.paced  # type: ignore[method-assign]
        self.recorder = BusRecorder(can.Bus(interface="virtual", channel=channel))
        self.host = can.Bus(interface="virtual", channel=channel)
        self.dt = profile.rates.command_dt
        self._marker = 0

    def steps(self, n: int) -> None:
        for _ in range(n):
            self.step()

    def paced(self) -> Iterator[int]:
        """The bridge's pacing in lockstep: each of its ticks one period after the last."""
        k = 0
        while True:
            self.advance()
            yield k
            k += 1

    def thaw(self) -> None:
        self.thaw_clock.thaw()
        self.emulator.start()

    def measured(self) -> np.ndarray:
        joints = self.bridge.link.joints()
        assert joints is not None
        return np.asarray(joints[0])


def locked(profile: ArmProfile, *, gripper_width: float = 0.0) -> Iterator[FaultLockstep]:
    rig = FaultLockstep(profile, gripper_width=gripper_width)
    try:
        rig.start()
        rig.lock()
        yield rig
    finally:
        rig.close()


@pytest.fixture
def rig() -> Iterator[FaultLockstep]:
    yield from locked(fast_profile())


@pytest.fixture
def rig_50ms() -> Iterator[FaultLockstep]:
    """The real feedback timeout, 50 ms (10 ticks)."""
    yield from locked(fast_profile(feedback_stale_timeout_s=0.05))


def policy(
    bridge: ArmBridge, goal: np.ndarray, every: int = 13, steps: int = 30
) -> Callable[[TickResult], None]:
    """A 15 Hz policy: every ``every`` ticks a fresh chunk from the current plan toward goal,
    reaching it in ``steps`` action steps (the first one a step ahead of the held target: a
    chunk that began at it would mostly replay it, 13 ticks being less than one action step)."""

    def on_tick(res: TickResult) -> None:
        assert bridge.queue is not None
        if bridge.timer.ticks % every == 0:
            chunk = chunk_toward(bridge.queue.hold_target, goal, steps + 1)[1:]
            bridge.push_chunk(chunk, bridge.queue.next_step)

    return on_tick


def walk(start: np.ndarray, goal: np.ndarray, step: float = 0.1, n: int = 20) -> np.ndarray:
    """A chunk of ``n`` actions from ``start`` toward ``goal``, at most ``step`` per value and
    action step (1.5 rad/s at 15 Hz), staying at the goal once there."""
    s, g = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    chunk = s + np.clip(g - s, -step, step) * np.arange(1, n + 1)[:, None]
    return np.where(np.abs(chunk - s) > np.abs(g - s), g, chunk).astype(np.float32)


def no_power_cut(frames: Frames) -> None:
    """Nothing dropped the arm: no disable and no reset."""
    assert count(frames, 0x471, action="disable") == 0
    assert count(frames, 0x150, estop="resume") == 0


def gripper_commands(frames: Frames) -> list[r.Frame]:
    return [decode(i, d) for _, i, d in frames if i == 0x159]


def last_feedback_index(frames: Frames, before: int) -> int:
    return max(k for k, (_, i, _) in enumerate(frames[:before]) if i in (0x2A5, 0x2A6, 0x2A7))


def estop_index(frames: Frames) -> int:
    return next(k for k, (_, i, d) in enumerate(frames) if i == 0x150 and d[0] == 0x01)


def command_sets_between(frames: Frames, a: int, b: int) -> int:
    return sum(1 for _, i, _ in frames[a:b] if i == 0x157)


def ticks(profile: ArmProfile, seconds: float) -> int:
    return round(seconds * profile.rates.command_hz)


def ran_for(n: int, profile: ArmProfile, seconds: float) -> bool:
    """``run(seconds)`` ticked ``n`` times: ``seconds`` of ticks, or one more where the fake
    clock's sum of 5 ms steps lands a rounding error short of the end (it depends on the real
    monotonic time the clock was frozen at)."""
    return n - ticks(profile, seconds) in (0, 1)


# --- hold tier --------------------------------------------------------------------------------


def brake_ticks(profile: ArmProfile) -> int:
    """Ticks a brake takes at most, from any state within the smoothing limits: ramping a full
    acceleration down (a/j), then the jerk-limited stop from full speed (v/a + a/j)."""
    lim, g = profile.limits, profile.gripper
    dofs = [*zip(lim.velocity, lim.acceleration, lim.jerk, strict=True)]
    dofs.append((g.velocity, g.acceleration, g.jerk))
    worst = max(v / a + 2 * a / j for v, a, j in dofs)
    return math.ceil(worst / profile.rates.command_dt)


def test_no_fresh_chunk_decelerates_and_holds_then_resumes(rig: FaultLockstep) -> None:
    bridge, profile = rig.bridge, rig.profile
    feed = policy(bridge, GOAL)
    pushed: list[int] = []  # the ticks after which a fresh chunk went in

    def moving(res: TickResult) -> None:
        feed(res)
        if bridge.timer.ticks % 13 == 0:
            pushed.append(bridge.timer.ticks)

    bridge.run(0.6, on_tick=moving)  # moving toward GOAL: 120 ticks
    assert ran_for(bridge.timer.ticks, profile, 0.6)
    assert motion_of(bridge) is Motion.TRACKING and not bridge.faults
    # The policy stalls: past the 0.3 s command timeout (60 ticks) the bridge brakes, and after
    # at most brake_ticks ticks of braking it holds still. Tick until 20 ticks past that bound.
    held: list[tuple[int, np.ndarray]] = []  # (tick, what was sent) of the holding ticks
    limit = bridge.timer.ticks + 4000  # a hold that never comes fails below, not by hanging

    def count_holding(res: TickResult) -> None:
        if res.motion is Motion.HOLDING:
            assert res.sent is not None  # powered: a command every tick
            held.append((bridge.timer.ticks, res.sent))

    bound = brake_ticks(profile) + 20
    bridge.run(
        on_tick=count_holding, until=lambda: len(held) >= bound or bridge.timer.ticks >= limit
    )
    assert len(held) >= bound
    assert motion_of(bridge) is Motion.HOLDING and Fault.NO_FRESH_CHUNK in bridge.faults
    timeout = ticks(profile, profile.safety.command_timeout_s)
    first = held[0][0]
    assert timeout <= first - pushed[-1] <= timeout + 1  # it braked at the timeout, not before
    assert [t for t, _ in held] == list(range(first, first + len(held)))  # and held on
    sent = np.array([q for _, q in held])
    # Still after brake_ticks at most. Within 1e-12 rad, not bit for bit: the smoother's last
    # steps may creep by a rounding unit (5.6e-17 rad seen), far below the frames' 1.7e-5 rad
    # resolution, which the exact check on the bus below holds to.
    assert np.abs(sent[brake_ticks(profile) :] - sent[-1]).max() <= 1e-12
    frames = rig.frames()
    commands = np.array([q for _, q in joint_commands(frames)])
    deltas = np.abs(np.diff(commands, axis=0))
    steps = deltas.max(axis=1)
    assert steps[-20:].max() == 0.0  # holding: the same command, still sent every tick
    assert steps.max() < 0.02  # and it got there by braking, not by a jump:
    vmax = np.asarray(profile.limits.velocity) * profile.rates.command_dt
    assert np.all(deltas <= vmax * 1.02 + 2 * JOINT_LSB)  # within the speed limit every tick
    assert steps[len(commands) - len(held) - 1] > 10 * JOINT_LSB  # moving into the brake
    assert count(frames, 0x150) == 0 and bridge.state is BridgeState.ACTIVE
    no_power_cut(frames)
    stopped = commands[-1]
    run_ticks(bridge, 100, policy(bridge, GOAL))  # fresh chunks again: it moves on
    assert motion_of(bridge) is Motion.TRACKING
    later = np.array([q for _, q in joint_commands(rig.frames())])[-1]
    assert np.abs(later - stopped).max() > 0.02


def test_non_finite_and_over_limit_targets_never_reach_the_bus(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    assert bridge.queue is not None
    bad = np.tile(GOAL, (30, 1)).astype(np.float32)
    bad[5, 2] = np.nan
    with pytest.raises(r.NonFiniteError):
        bridge.push_chunk(bad, bridge.queue.next_step)
    # Past the safe limits on joint3, joint5, joint6 and the gripper. Clipped to them, the pose
    # is clear of the keep-out boxes, so the arm goes there (with every joint past its limits,
    # the clipped pose is inside the base box: a keep-out hold from the first tick, which never
    # tests the limits).
    wild = np.tile([0.3, 0.5, 2.0, -0.3, -3.0, 9.0, 1.0], (30, 1)).astype(np.float32)
    lower, upper = rig.profile.limits.safe_lower, rig.profile.limits.safe_upper
    start = np.asarray(bridge.queue.hold_target[:6], dtype=np.float64)  # the activation pose
    # The lockstep's limp arm does not sink before the enable: it starts inside the safe limits
    # (joint3 at -0.04, 5 mrad from its safe bound, where the wild target drives it).
    assert np.all((start >= lower) & (start <= upper)), start

    def wild_policy(res: TickResult) -> None:  # keeps asking, so it never holds for a timeout
        assert bridge.queue is not None
        if bridge.timer.ticks % 13 == 0:
            bridge.push_chunk(wild, bridge.queue.next_step)

    bridge.push_chunk(wild, bridge.queue.next_step)
    bridge.run(2.5, on_tick=wild_policy)
    frames = rig.frames()
    qs = np.array([q for _, q in joint_commands(frames)])
    assert ran_for(len(qs), rig.profile, 2.5) and np.all(np.isfinite(qs))
    assert np.all(qs >= np.asarray(lower) - 1e-5), qs.min(axis=0)
    assert np.all(qs <= np.asarray(upper) + 1e-5), qs.max(axis=0)
    assert not bridge.faults and motion_of(bridge) is Motion.TRACKING
    # Driven right up to the safe bounds (and the gripper to its widest).
    assert qs[-1, 2] > upper[2] - 1e-4 and qs[-1, 5] > upper[5] - 1e-4, qs[-1]
    assert qs[-1, 4] < lower[4] + 1e-4, qs[-1]
    widths = [number(f, "stroke_m") for f in gripper_commands(frames)]
    assert max(widths) <= rig.profile.gripper.width_max + 1e-6
    assert max(widths) > rig.profile.gripper.width_max - 1e-4


def test_a_target_in_a_keep_out_box_holds_and_never_reaches_the_bus(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    kin = PiperKinematics(rig.profile)  # the bridge's own checks are what is under test
    assert bridge.queue is not None

    def at_the_box(res: TickResult) -> None:  # a policy walking the wrist into the base
        assert bridge.queue is not None
        if bridge.timer.ticks % 13 == 0:
            bridge.push_chunk(walk(bridge.queue.hold_target, KEEP_OUT_Q), bridge.queue.next_step)

    results: list[TickResult] = []

    def on_tick(res: TickResult) -> None:
        results.append(res)
        at_the_box(res)

    bridge.push_chunk(walk(bridge.queue.hold_target, KEEP_OUT_Q), bridge.queue.next_step)
    bridge.run(1.2, on_tick=on_tick)
    assert any(Fault.TARGET_REJECTED in res.faults for res in results)
    assert not any(Fault.NO_FRESH_CHUNK in res.faults for res in results)  # the box held it
    assert motion_of(bridge) is Motion.HOLDING
    assert bridge.state is BridgeState.ACTIVE  # a hold, not an e-stop
    frames = rig.frames()
    commands = joint_commands(frames)
    assert commands and all(not kin.keep_out_hits(q) for _, q in commands)
    # It was driven at the box (joint5 from 0 toward 1.18; the box starts near 0.96), and
    # stopped short of it: the plan went on into it.
    assert max(q[4] for _, q in commands) > 0.6
    assert kin.keep_out_hits(KEEP_OUT_Q[:6])
    assert count(frames, 0x150) == 0
    no_power_cut(frames)


def test_over_limit_reported_by_the_arm_holds_and_clears(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    assert motion_of(bridge) is Motion.TRACKING
    rig.emulator.report_over_limit([2])
    results: list[TickResult] = []

    def on_tick(res: TickResult) -> None:
        results.append(res)
        policy(bridge, GOAL)(res)

    bridge.run(0.3, on_tick=on_tick)
    assert Fault.TARGET_REJECTED in bridge.faults and motion_of(bridge) is Motion.HOLDING
    # The next feedback period reports it: the bridge holds from the first tick that sees it.
    assert Fault.TARGET_REJECTED in results[0].faults and results[0].motion is Motion.HOLDING
    assert all(res.motion is Motion.HOLDING for res in results)
    rig.emulator.clear_reported_faults()
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    assert motion_of(bridge) is Motion.TRACKING and bridge.state is BridgeState.ACTIVE
    assert not bridge.faults
    frames = rig.frames()
    assert count(frames, 0x150) == 0
    no_power_cut(frames)


def test_step_clamp_against_feedback_is_the_last_check() -> None:
    rig = FaultLockstep(fast_profile())
    try:
        # Feedback 120 ms (24 ticks) late from the start (a gap that size mid-run would be a
        # stale-feedback e-stop): the arm looks behind its commands, so the clamp must bite.
        rig.emulator.faults.feedback_delay_s = 0.12
        rig.start()
        rig.lock()
        _check_step_clamp(rig)
    finally:
        rig.close()


def _check_step_clamp(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    results: list[TickResult] = []

    fast = policy(bridge, GOAL, steps=4)  # targets far ahead: Ruckig at its speed limit

    def on_tick(res: TickResult) -> None:
        results.append(res)
        fast(res)

    bridge.run(1.5, on_tick=on_tick)
    assert bridge.state is BridgeState.ACTIVE
    assert sum(res.step_clamped for res in results) > 50
    frames = rig.frames()
    clamp = np.asarray(rig.profile.safety.step_clamp_joint)
    latest: dict[int, tuple[float, float]] = {}
    parts: dict[int, tuple[float, ...]] = {}
    checked = 0
    # Replay the bus in order: every command set against the joint feedback before it. In
    # lockstep nothing arrives during a tick, so that is exactly the feedback the tick clamped
    # against: the slack is the codec's rounding of the command.
    slack = 1.5 * JOINT_LSB
    worst = 0.0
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
                worst = max(worst, float((np.abs(cmd - fb) - clamp).max()))
                checked += 1
                parts = {}
    assert checked > 250
    assert worst > -JOINT_LSB  # the clamp was reached, not only approached


def test_lost_feedback_frames_are_tolerated(rig_50ms: FaultLockstep) -> None:
    """30 % of feedback frames lost at random, against the real 50 ms (10 tick) timeout: the
    joints still arrive well within it (a 10-tick gap has odds of 0.3^10), so the arm keeps
    tracking, no e-stop."""
    rig = rig_50ms
    bridge = rig.bridge
    rig.emulator.faults.drop_probability = 0.3
    bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert bridge.state is BridgeState.ACTIVE and Fault.FEEDBACK_STALE not in bridge.faults
    assert motion_of(bridge) is Motion.TRACKING
    assert rig.emulator.counters.feedback_dropped > 500
    frames = rig.frames()
    assert count(frames, 0x150) == 0
    assert ran_for(len(joint_commands(frames)), rig.profile, 1.0)  # a command every tick


# --- e-stop tier ------------------------------------------------------------------------------


@pytest.mark.parametrize("what", ["all", "joints_only"])
def test_silent_feedback_estops_within_100_ms(rig_50ms: FaultLockstep, what: str) -> None:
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
    # From the last joint frame to the e-stop: at most 20 command ticks (100 ms at 200 Hz); the
    # 50 ms timeout itself is 10 ticks.
    between = command_sets_between(frames, silence, stop)
    assert between <= 20
    assert between >= ticks(rig.profile, 0.05) - 1  # not before the timeout: a stale e-stop
    assert not any(i == 0x157 for _, i, _ in frames[stop:])  # nothing commanded after it
    no_power_cut(frames)


def test_collision_reported_by_the_arm_estops(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    bridge.run(0.3, on_tick=policy(bridge, GOAL))
    rig.emulator.inject_collision()
    with pytest.raises(SafetyStopError) as err:
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert err.value.fault is Fault.ARM_COLLISION
    frames = rig.frames()
    assert count(frames, 0x150, estop="quick_stop") >= 1
    no_power_cut(frames)


def test_joint_comm_error_reported_by_the_arm_estops(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    bridge.run(0.2, on_tick=policy(bridge, GOAL))
    rig.emulator.report_comm_error([3])
    with pytest.raises(SafetyStopError) as err:
        bridge.run(1.0, on_tick=policy(bridge, GOAL))
    assert err.value.fault is Fault.ARM_ERROR
    assert count(rig.frames(), 0x150, estop="quick_stop") >= 1


def test_transient_send_errors_hold_then_recover_without_an_estop(rig: FaultLockstep) -> None:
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


def test_repeated_send_failures_estop(rig: FaultLockstep) -> None:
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


def test_bus_off_estops_and_recovers_through_rest(rig: FaultLockstep) -> None:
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
    rig.steps(1)  # the tick resends the e-stop, now that the bus takes it
    frames = rig.frames()
    assert count(frames, 0x150, estop="quick_stop") >= 1
    no_power_cut(frames)
    # Recovery only from rest, by an explicit call: the reset drops the arm.
    rig.emulator.move_by_hand(AWAY)
    rig.steps(10)
    with pytest.raises(NotAtRestError):
        bridge.recover()
    assert count(rig.frames(), 0x150, estop="resume") == 0
    rig.emulator.move_by_hand(rig.profile.safety.rest_pose)
    rig.steps(10)
    rig.thaw()  # the reset and the enable wait on the arm's replies: in real time
    bridge.recover(timeout_s=PATIENCE_S)
    assert state_of(bridge) is BridgeState.INACTIVE
    assert count(rig.frames(), 0x150, estop="resume") == 1
    bridge.activate()  # and it runs again, holding the rest pose
    rig.lock()
    bridge.run(0.1)
    assert state_of(bridge) is BridgeState.ACTIVE and not bridge.faults
    np.testing.assert_allclose(rig.measured(), rig.profile.safety.rest_pose, atol=0.08)


# --- hold then e-stop tier ---------------------------------------------------------------------


@pytest.fixture
def gripping_rig() -> Iterator[FaultLockstep]:
    """The gripper open at 5 cm, to close on a 2 cm object."""
    yield from locked(fast_profile(), gripper_width=0.05)


def _grip_then(rig: FaultLockstep) -> int:
    """Close the gripper on an object, moving; return a bus index."""
    bridge = rig.bridge
    rig.emulator.dynamics.object_width = 0.02
    grasp = GOAL.copy()
    grasp[6] = 0.0  # close on it
    bridge.run(1.1, on_tick=policy(bridge, grasp, steps=8))
    assert rig.emulator.dynamics.gripper_width == pytest.approx(0.02, abs=1e-4)  # on it
    assert motion_of(bridge) is Motion.TRACKING
    return len(rig.frames())


def _held_then_stopped(rig: FaultLockstep, mark: int, before: int) -> None:
    """From ``mark`` on: ``before`` ticks until the fault, then a hold of hold_then_estop_s,
    decelerating, powered, the grip kept, then the e-stop."""
    frames = rig.frames()
    stop = estop_index(frames[mark:]) + mark
    after = frames[mark:stop]
    commands = np.array([q for _, q in joint_commands(after)])
    hold_ticks = ticks(rig.profile, rig.profile.safety.hold_then_estop_s)
    # It held, powered, for the whole hold time before the e-stop (and not longer).
    assert hold_ticks <= len(commands) - before <= hold_ticks + 1, len(commands)
    assert np.abs(np.diff(commands, axis=0)).max() < 0.02  # decelerating, no jump
    held = np.abs(np.diff(commands[before:], axis=0)).max(axis=1)
    assert held[-1] < held[0]  # slower at the e-stop than at the fault
    grips = gripper_commands(after)
    assert all(f["enable"] == "enable" for f in grips)  # the gripper keeps its grip
    assert max(number(f, "stroke_m") for f in grips) <= 0.02  # never opened past the object
    no_power_cut(frames)


def test_exception_in_user_code_holds_then_estops_and_reraises(gripping_rig: FaultLockstep) -> None:
    rig = gripping_rig
    bridge = rig.bridge
    mark = _grip_then(rig)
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
    _held_then_stopped(rig, mark, before=3)


def test_exception_in_a_with_block_holds_then_estops(gripping_rig: FaultLockstep) -> None:
    rig = gripping_rig
    bridge = rig.bridge
    mark = _grip_then(rig)
    with pytest.raises(KeyError), bridge:
        rig.steps(5)
        raise KeyError("user code driving ticks itself")
    assert state_of(bridge) is BridgeState.ESTOPPED
    _held_then_stopped(rig, mark, before=5)


def signal_at_tick(bridge: ArmBridge, signum: int, tick: int) -> Callable[[TickResult], None]:
    """An on_tick that walks toward GOAL and raises ``signum`` at its ``tick``-th call.
    raise_signal runs the handler before it returns: a timer thread's os.kill could land before
    run() installed its handler, or after it restored the previous one, and end the process."""
    calls = 0
    feed = policy(bridge, GOAL)

    def on_tick(res: TickResult) -> None:
        nonlocal calls
        calls += 1
        if calls == tick:
            signal.raise_signal(signum)
        feed(res)

    return on_tick


@pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(), reason="signals need main"
)
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_hold_then_estop(gripping_rig: FaultLockstep, signum: int) -> None:
    rig = gripping_rig
    bridge = rig.bridge
    mark = _grip_then(rig)
    bridge.run(5.0, on_tick=signal_at_tick(bridge, signum, 20))  # returns after the stop
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    _held_then_stopped(rig, mark, before=20)
    assert signal.getsignal(signum) is not None  # the previous handler is back


def test_recovery_is_refused_away_from_rest(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    bridge.run(0.8, on_tick=policy(bridge, GOAL))
    bridge.estop()
    rig.steps(10)
    assert count(rig.frames(), 0x150, estop="quick_stop") >= 1
    rig.emulator.move_by_hand(AWAY)  # wherever the damped descent left it: not folded
    rig.steps(10)
    with pytest.raises(NotAtRestError):
        bridge.recover()
    assert count(rig.frames(), 0x150, estop="resume") == 0
    assert math.isfinite(float(rig.measured()[1]))
