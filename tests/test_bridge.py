"""The robot bridge against the emulator on a bus: lifecycle, configure checks, activation
without a jump, the tick's pipeline. Assertions are on the frames on the bus (a recorder on the
same bus, decoded with our codec) and on states, never on log text or wall-clock durations.

The suite runs on python-can's virtual bus, and on ``vcan0`` where the kernel has one.
Fault reactions are in test_bridge_faults.py; both use the rig defined here.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import numpy.typing as npt
import pytest
from bus_doubles import BusRecorder, FaultInjectingBus

from cueflow_rt import _rust as r
from cueflow_rt.arm.bridge import ArmBridge, BridgeState, Motion, TickResult
from cueflow_rt.arm.bus_io import BRIDGE_FEEDBACK_FILTERS, ArmLink
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.errors import (
    BusOffError,
    EnableTimeoutError,
    FirmwareLimitsMismatchError,
    FirmwareMismatchError,
    LifecycleError,
)
from cueflow_rt.arm.fields import number, numbers, text
from cueflow_rt.config import ArmProfile, load_arm_profile

FloatArray = npt.NDArray[np.float64]
# Codec resolution: 0.001 deg for joints, 0.001 mm for the gripper.
JOINT_LSB = np.pi / 180_000.0
MARKER_ID = 0x7FF  # not a PiPER frame: the arm and the bridge ignore it
# A bound on waiting for frames already sent, not a timing claim: generous, so that a machine
# busy with other work delays a test instead of failing it.
SYNC_TIMEOUT_S = 30.0


def _vcan0_reason() -> str | None:
    if not os.path.exists("/sys/class/net/vcan0"):
        return "no vcan0 interface (this kernel has no CAN, or vcan0 is not set up)"
    try:
        socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"SocketCAN unusable: {exc}"
    return None


def fast_profile(**safety: Any) -> ArmProfile:
    """The emulated profile with short timeouts, so faults play out in a fraction of a second.

    The feedback timeout goes the other way, 50 ms -> 250 ms: the emulator thread shares this
    process (and a loaded CI machine) with the bridge, and a 50 ms stall of it is a real
    stale-feedback e-stop in a test about something else. The tests of that fault use 50 ms.
    """
    base = load_arm_profile("piper_emulated")
    defaults: dict[str, Any] = {
        "command_timeout_s": 0.3,
        "hold_then_estop_s": 0.25,
        "feedback_stale_timeout_s": 0.25,
    }
    return dataclasses.replace(base, safety=dataclasses.replace(base.safety, **(defaults | safety)))


@dataclass
class Rig:
    profile: ArmProfile
    emulator: PiperEmulator
    bridge: ArmBridge
    recorder: BusRecorder
    faulty: FaultInjectingBus  # the bridge's bus: inject send failures here
    host: can.BusABC  # a spare end of the bus for tests that play a second host
    _marker: int = 0

    def ready(self) -> None:
        self.bridge.configure()
        self.bridge.activate()

    def sync(self) -> None:
        """Wait until the recorder has everything sent so far: a marker frame (an ID the arm
        does not use) from the spare host end arrives behind it, in bus order."""
        self._marker += 1
        tag = self._marker.to_bytes(8, "big")
        self.host.send(can.Message(arbitration_id=MARKER_ID, data=tag, is_extended_id=False))
        deadline = time.monotonic() + SYNC_TIMEOUT_S
        while time.monotonic() < deadline:
            if any(i == MARKER_ID and d == tag for _, i, d in self.recorder.frames()[-4000:]):
                return
            time.sleep(0.001)
        raise AssertionError(f"the recorder did not see the marker frame in {SYNC_TIMEOUT_S} s")

    def frames(self, since: float = 0.0) -> list[tuple[float, int, bytes]]:
        self.sync()
        return [f for f in self.recorder.frames() if f[0] >= since and f[1] != MARKER_ID]


BUS_KINDS = ["virtual", "vcan0"]


def choose_bus(request: pytest.FixtureRequest) -> str:
    kind: str = request.param
    if kind == "vcan0" and (why := _vcan0_reason()) is not None:
        pytest.skip(why)
    return kind


@pytest.fixture(params=BUS_KINDS)
def bus_kind(request: pytest.FixtureRequest) -> str:
    return choose_bus(request)


def make_rig(bus_kind: str, profile: ArmProfile, **emulator_kw: object) -> Rig:
    if bus_kind == "virtual":
        channel = f"bridge_{uuid.uuid4().hex[:10]}"

        def open_end() -> can.BusABC:
            return can.Bus(interface="virtual", channel=channel)
    else:

        def open_end() -> can.BusABC:
            return can.Bus(interface="socketcan", channel="vcan0")

    emulator = PiperEmulator(open_end(), profile, **emulator_kw)  # type: ignore[arg-type]
    recorder = BusRecorder(open_end())
    faulty = FaultInjectingBus(open_end())
    bridge = ArmBridge(
        profile, faulty, configure_timeout_s=SYNC_TIMEOUT_S, enable_timeout_s=SYNC_TIMEOUT_S
    )
    emulator.start()
    return Rig(profile, emulator, bridge, recorder, faulty, open_end())


@pytest.fixture
def rig(bus_kind: str) -> Iterator[Rig]:
    # The emulator's thread runs in real time here: a feedback timeout of a second keeps a stall
    # of a busy machine from e-stopping a test about something else (the stale-feedback tests
    # run on the lockstep rig of test_bridge_faults.py, at the real 50 ms).
    rig = make_rig(bus_kind, fast_profile(feedback_stale_timeout_s=1.0))
    try:
        yield rig
    finally:
        close_rig(rig)


def close_rig(rig: Rig) -> None:
    rig.bridge.close()
    rig.emulator.stop()
    rig.recorder.close()
    rig.faulty.shutdown()
    rig.host.shutdown()
    rig.emulator.bus.shutdown()
    assert rig.emulator.error is None


# --- decoding what is on the bus ------------------------------------------------------------


def decode(can_id: int, data: bytes) -> r.Frame:
    frame = r.decode_frame(can_id, data)
    assert isinstance(frame, r.Frame)
    return frame


def joint_commands(frames: list[tuple[float, int, bytes]]) -> list[tuple[float, FloatArray]]:
    """Complete 0x155-0x157 sets, in order, with the time of their last frame."""
    out: list[tuple[float, FloatArray]] = []
    parts: dict[int, tuple[float, ...]] = {}
    for t, can_id, data in frames:
        if 0x155 <= can_id <= 0x157:
            parts[can_id] = numbers(decode(can_id, data), "q_rad")
            if can_id == 0x157 and len(parts) == 3:
                out.append((t, np.array([v for i in (0x155, 0x156, 0x157) for v in parts[i]])))
                parts = {}
    return out


def count(frames: list[tuple[float, int, bytes]], can_id: int, **fields: object) -> int:
    n = 0
    for _, i, data in frames:
        if i == can_id:
            f = decode(i, data)
            if all(f[k] == v for k, v in fields.items()):
                n += 1
    return n


def chunk_toward(
    start: npt.ArrayLike, goal: npt.ArrayLike, steps: int = 30
) -> npt.NDArray[np.float32]:
    return np.linspace(np.asarray(start), np.asarray(goal), steps).astype(np.float32)


def state_of(bridge: ArmBridge) -> BridgeState:
    return bridge.state  # a call, so the type checker does not keep an earlier narrowing


def motion_of(bridge: ArmBridge) -> Motion:
    return bridge.motion


def wait_for(done: Callable[[], bool]) -> None:
    """Wait for ``done`` (something the emulator's thread does), within SYNC_TIMEOUT_S."""
    deadline = time.monotonic() + SYNC_TIMEOUT_S
    while not done():
        assert time.monotonic() < deadline, "the condition did not come true"
        time.sleep(0.002)


def tick_until(bridge: ArmBridge, done: Callable[[], bool]) -> None:
    """Tick (draining feedback) until ``done``, within a generous bound (SYNC_TIMEOUT_S)."""
    deadline = time.monotonic() + SYNC_TIMEOUT_S
    while not done():
        assert time.monotonic() < deadline, "the condition did not come true"
        bridge.tick()
        time.sleep(0.005)


def run_ticks(
    bridge: ArmBridge, ticks: int, on_tick: Callable[[TickResult], None] | None = None
) -> None:
    """``bridge.run`` for a number of ticks, not seconds: the smoother advances one command
    period a tick however late the tick comes, so motion is measured in ticks."""
    end = bridge.timer.ticks + ticks
    bridge.run(on_tick=on_tick, until=lambda: bridge.timer.ticks >= end)


def measured(rig: Rig) -> FloatArray:
    joints = rig.bridge.link.joints()
    assert joints is not None
    return np.asarray(joints[0])


# --- lifecycle and configure ------------------------------------------------------------------


def test_configure_checks_firmware_and_writes_then_reads_back_limits(rig: Rig) -> None:
    bridge, profile = rig.bridge, rig.profile
    bridge.configure()
    assert bridge.state is BridgeState.INACTIVE
    assert str(bridge.firmware) == "S-V1.6-3"
    frames = rig.frames()
    ids = [i for _, i, _ in frames]
    assert 0x4AF in ids
    writes = [decode(i, d) for _, i, d in frames if i == 0x474]
    assert [int(number(f, "motor")) for f in writes] == [1, 2, 3, 4, 5, 6]
    for f, lo, hi, v in zip(
        writes,
        profile.limits.lower,
        profile.limits.upper,
        profile.firmware_limits.max_speed,
        strict=True,
    ):
        assert number(f, "min_angle_rad") == pytest.approx(lo, abs=1e-3)
        assert number(f, "max_angle_rad") == pytest.approx(hi, abs=1e-3)
        assert number(f, "max_speed_radps") == pytest.approx(v)
    assert count(frames, 0x475, apply_acc=True) == 6
    assert count(frames, 0x47A, levels=profile.firmware_limits.crash_protection_level) == 1
    assert count(frames, 0x47D, max_stroke_mm=profile.gripper.max_stroke_setting_mm) == 1
    # Read back: every query, after every write.
    last_write = max(k for k, i in enumerate(ids) if i in (0x474, 0x475, 0x47A, 0x47D))
    first_query = min(k for k, i in enumerate(ids) if i == 0x472)
    assert first_query > last_write and ids.count(0x472) == 12 and ids.count(0x473) == 6
    assert ids.count(0x47C) == 6 and 0x47B in ids and 0x47E in ids
    assert bridge.firmware_limits is not None
    assert bridge.firmware_limits.gripper_max_stroke_mm == 70
    # Nothing that could move the arm.
    assert not set(ids) & {0x150, 0x151, 0x155, 0x156, 0x157, 0x159, 0x471}


def test_firmware_outside_the_profile_is_refused_before_anything_is_written(
    bus_kind: str,
) -> None:
    rig = make_rig(bus_kind, fast_profile(), firmware="S-V1.8-8")  # the V3 MIT layout
    try:
        with pytest.raises(FirmwareMismatchError, match=r"S-V1\.8-8"):
            rig.bridge.configure()
        assert rig.bridge.state is BridgeState.UNCONFIGURED
        with pytest.raises(LifecycleError):
            rig.bridge.activate()
        ids = {i for _, i, _ in rig.frames()}
        assert 0x4AF in ids
        assert not ids & {0x474, 0x475, 0x47A, 0x47D, 0x471, 0x151, 0x155, 0x150}
    finally:
        close_rig(rig)


def test_firmware_limits_that_do_not_read_back_are_refused(rig: Rig) -> None:
    rig.emulator.faults.ignore_limit_writes = True
    with pytest.raises(FirmwareLimitsMismatchError, match="joint1 max speed"):
        rig.bridge.configure()
    assert rig.bridge.state is BridgeState.UNCONFIGURED
    assert not {i for _, i, _ in rig.frames()} & {0x471, 0x151, 0x155}


def test_a_limit_read_back_outside_the_setters_range_is_refused(rig: Rig) -> None:
    # The arm answers 0x472 with a max speed the 0x474 setter cannot take (52.8 rad/s, range
    # 0-3). The codec reads the reply as it comes, so the drain keeps it; the comparison refuses.
    rig.emulator.faults.reply_fields[0x473] = {"max_speed_radps": 52.8}
    with pytest.raises(
        FirmwareLimitsMismatchError, match=r"joint1 max speed: wrote 1\.5000, read 52\.8000"
    ):
        rig.bridge.configure()
    assert rig.bridge.state is BridgeState.UNCONFIGURED
    assert rig.bridge.link.decode_errors == 0
    assert not {i for _, i, _ in rig.frames()} & {0x471, 0x151, 0x155}


def test_a_pendant_gain_read_back_outside_its_range_is_refused(rig: Rig) -> None:
    # 0x47E with a 17 % gain (the 0x47D setter takes 100-200): configure wrote 100.
    rig.emulator.faults.reply_fields[0x47E] = {"pendant_gain_percent": 17}
    with pytest.raises(
        FirmwareLimitsMismatchError, match="gripper pendant gain: wrote 100 %, read 17 %"
    ):
        rig.bridge.configure()
    assert rig.bridge.state is BridgeState.UNCONFIGURED
    assert rig.bridge.link.decode_errors == 0


# A pose the limp emulated arm keeps (every gravity torque well under the joints' stiction),
# inside the safe limits and clear of the keep-out boxes: upper arm up, forearm folded back.
BALANCED_Q = [0.0, 1.4, -2.8, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("start", ["folded", "balanced"])
def test_activation_enables_then_holds_the_measured_pose(bus_kind: str, start: str) -> None:
    # "folded": the emulator starts at the rest pose and, limp until enabled, joint2/joint3 sink
    # onto their stops (the vendor limit, inside the 2-degree margin) by a time that depends on
    # how fast configure ran. "balanced": the arm stays where it starts, inside the safe limits.
    q0 = BALANCED_Q if start == "balanced" else None
    rig = make_rig(bus_kind, fast_profile(), q0=q0)
    try:
        bridge = rig.bridge
        bridge.configure()
        t0 = time.monotonic()
        bridge.activate()
        q_act = measured(rig)
        results = [bridge.tick() for _ in range(20)]
        frames = rig.frames(t0)
        ids = [i for _, i, _ in frames]
        assert count(frames, 0x471, motor=7, action="enable") >= 1
        assert ids.index(0x471) < ids.index(0x155)  # enabled before the first command
        gripper_enable = next(decode(i, d) for _, i, d in frames if i == 0x159)
        assert text(gripper_enable, "enable") == "enable"
        commands = joint_commands(frames)
        assert len(commands) == 20
        # No chunk yet: the first command is the pose the arm is in (no jump), and every joint
        # inside the safe limits stays there. A joint in the margin is led into the safe limits
        # (never commanded at the vendor limit for long, piper_sdk#94): only inward, monotonic,
        # never past the safe limit.
        profile = rig.profile
        safe = np.clip(q_act, profile.limits.safe_lower, profile.limits.safe_upper)
        lo, hi = np.minimum(q_act, safe) - JOINT_LSB, np.maximum(q_act, safe) + JOINT_LSB
        qs = np.array([q for _, q in commands])
        np.testing.assert_allclose(qs[0], q_act, atol=JOINT_LSB)
        assert np.all(qs >= lo) and np.all(qs <= hi), (q_act, qs)
        assert np.all(np.diff(qs, axis=0) * np.sign(safe - q_act) >= -JOINT_LSB)
        if start == "balanced":
            np.testing.assert_allclose(q_act, BALANCED_Q, atol=JOINT_LSB)
            np.testing.assert_allclose(qs, np.tile(q_act, (20, 1)), atol=JOINT_LSB)
        for res, (_, q) in zip(results, commands, strict=True):  # tick() returns what was sent
            assert res.sent is not None and res.motion is Motion.TRACKING
            np.testing.assert_allclose(res.sent[:6], q, atol=JOINT_LSB)
        assert bridge.state is BridgeState.ACTIVE and not bridge.faults
    finally:
        close_rig(rig)


def test_enable_repeats_until_all_six_report_enabled(rig: Rig) -> None:
    # After a reset the arm swallows the first enable request (piper_sdk#66).
    rig.host.send(
        can.Message(arbitration_id=0x150, data=r.encode_frame(0x150, {"estop": "resume"}),
                    is_extended_id=False)
    )  # fmt: skip
    rig.bridge.configure()
    rig.bridge.activate()
    assert count(rig.frames(), 0x471, motor=7, action="enable") >= 2
    state = rig.bridge.link.state()
    assert state.all_enabled


def test_an_activation_that_fails_after_enabling_e_stops_the_arm(rig: Rig) -> None:
    # Joint 6's driver never reports (its 0x266 is silent), so the enable cannot be confirmed:
    # the bridge has sent enables the arm may have acted on, and must not read INACTIVE
    # while a powered arm holds with nothing commanding it.
    from cueflow_rt.arm.emulator_dynamics import ArmStatus

    bridge = rig.bridge
    bridge.configure()
    bridge.enable_timeout_s = 0.3
    rig.emulator.faults.silent_ids = frozenset({0x266})
    with pytest.raises(EnableTimeoutError):
        bridge.activate()
    assert state_of(bridge) is BridgeState.ESTOPPED
    frames = rig.frames()
    ids = [i for _, i, _ in frames]
    first_enable = ids.index(0x471)
    assert count(frames[first_enable:], 0x150, estop="quick_stop") >= 1
    # Damped, not powered off (once the emulator's thread has taken the frame).
    wait_for(lambda: rig.emulator.dynamics.status is ArmStatus.EMERGENCY_STOP)
    with pytest.raises(LifecycleError):
        bridge.activate()  # only recover() (at rest) leads out


def test_lifecycle_order_is_enforced(rig: Rig) -> None:
    bridge = rig.bridge
    with pytest.raises(LifecycleError):
        bridge.activate()
    with pytest.raises(LifecycleError):
        bridge.run(0.1)
    bridge.configure()
    with pytest.raises(LifecycleError):
        bridge.configure()
    res = bridge.tick()  # inactive: drains feedback, sends nothing
    assert res.sent is None and res.state is BridgeState.INACTIVE
    bridge.activate()
    bridge.deactivate()
    assert bridge.state is BridgeState.INACTIVE
    bridge.cleanup()
    assert state_of(bridge) is BridgeState.UNCONFIGURED


def test_configure_refuses_a_bus_that_is_off(rig: Rig) -> None:
    rig.faulty.bus_off()
    with pytest.raises(BusOffError):
        rig.bridge.configure()
    assert state_of(rig.bridge) is BridgeState.UNCONFIGURED
    assert rig.faulty.sent == 0


def test_an_arm_stopped_elsewhere_must_be_recovered_at_rest_before_activation(rig: Rig) -> None:
    bridge = rig.bridge
    bridge.configure()
    estop = r.encode_frame(0x150, {"estop": "quick_stop"})  # someone else's e-stop button
    rig.host.send(can.Message(arbitration_id=0x150, data=estop, is_extended_id=False))
    # Once the arm reports it (the emulator's thread may take a while to act on a loaded host).
    reported = bridge.link.wait(
        lambda s: s.status is not None and text(s.status, "arm_status") != "normal", 2.0
    )
    assert reported is not None
    with pytest.raises(LifecycleError, match="arm_error"):
        bridge.activate()
    assert count(rig.frames(), 0x471) == 0  # nothing enabled
    bridge.recover(timeout_s=SYNC_TIMEOUT_S)  # the folded arm is at rest: the reset may drop it
    assert count(rig.frames(), 0x150, estop="resume") == 1
    bridge.activate()
    assert state_of(bridge) is BridgeState.ACTIVE


def test_a_bridge_that_opens_its_bus_reads_only_what_it_needs() -> None:
    base = fast_profile()
    channel = f"bridge_own_{uuid.uuid4().hex[:10]}"
    profile = dataclasses.replace(base, can=dataclasses.replace(base.can, channel=channel))
    emulator = PiperEmulator(can.Bus(interface="virtual", channel=channel), profile)
    with emulator, ArmBridge(profile) as bridge:  # the profile's interface and channel
        bridge.configure()
        bridge.activate()
        bridge.run(0.2)
        state = bridge.link.state()
        assert state.joints_rad is not None and state.all_enabled
        assert state.end_pose is None  # 0x2A2-0x2A4 are filtered out
        assert all(h is None for h in state.driver_high)  # and 0x251-0x256
        assert bridge.state is BridgeState.ACTIVE
    emulator.bus.shutdown()


def test_a_drain_reads_past_the_frames_that_python_side_filters_reject() -> None:
    # On interfaces that filter in Python (virtual here), recv(0.0) returns None at a rejected
    # frame with more queued behind it; a drain that stopped there fell behind the arm by
    # 9 frames a period and read old feedback as new. One drain takes everything queued.
    channel = f"link_filters_{uuid.uuid4().hex[:10]}"
    arm_end = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel, can_filters=BRIDGE_FEEDBACK_FILTERS)
    link = ArmLink(bus)
    try:
        periods = 4
        for k in range(periods):  # as the arm sends them: end pose (not read), then the joints
            frames: list[tuple[int, dict[str, object]]] = [
                (0x2A2, {"x_m": 0.1, "y_m": 0.2}),
                (0x2A3, {"z_m": 0.3, "rx_rad": 0.0}),
                (0x2A4, {"ry_rad": 0.0, "rz_rad": 0.0}),
            ]
            frames += [(0x2A5 + p, {"q_rad": (0.01 * k, 0.02 * k)}) for p in range(3)]
            for can_id, fields in frames:
                data = r.encode_frame(can_id, fields)
                arm_end.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        assert link.drain() == 6 * periods  # the rejected frames are received, then dropped
        assert link.drain() == 0
        state = link.state()
        last = periods - 1
        assert state.joints_rad == pytest.approx([0.01 * last, 0.02 * last] * 3, abs=JOINT_LSB)
        assert state.end_pose is None  # the filters still hold
    finally:
        bus.shutdown()
        arm_end.shutdown()


class _SlowReceive(can.BusABC):
    """A bus whose every received frame costs ``wait_s`` on the test's clock, as a recv that
    waits for the GIL behind a busy thread of the same process does."""

    def __init__(self, bus: can.BusABC, clock: list[float], wait_s: float) -> None:
        self._bus, self._clock, self._wait_s = bus, clock, wait_s
        self._filters = None
        self._is_filtered = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._clock[0] += self._wait_s
        return msg, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)


def test_feedback_is_stamped_when_each_frame_is_taken_not_when_the_drain_began() -> None:
    # The stale-feedback e-stops this guards against: with a busy Python thread beside the
    # tick, each recv of a drain waited for the GIL, and frames stamped at the drain's start looked as old
    # as the whole drain (225 ms measured) though the newest had just arrived.
    channel = f"link_stamps_{uuid.uuid4().hex[:10]}"
    arm_end = can.Bus(interface="virtual", channel=channel)
    clock = [100.0]
    inner = can.Bus(interface="virtual", channel=channel)
    link = ArmLink(_SlowReceive(inner, clock, wait_s=0.03), clock=lambda: clock[0])
    try:
        for k in range(3):
            for p in range(3):
                data = r.encode_frame(0x2A5 + p, {"q_rad": (0.01 * k, 0.02 * k)})
                msg = can.Message(arbitration_id=0x2A5 + p, data=data, is_extended_id=False)
                arm_end.send(msg)
        assert link.drain() == 9  # 9 frames x 30 ms: the drain "took" 270 ms
        # A joint set is as old as its oldest pair: the last set's first frame was taken two
        # waits before its last. Stamped at the drain's start, all of it read 270 ms old.
        joints = link.joints()
        assert joints is not None
        assert joints[1] == pytest.approx(2 * 0.03, abs=1e-9)
        assert link.last_joint_frame_t == pytest.approx(100.0 + 9 * 0.03)
        clock[0] += 0.01
        joints = link.joints()
        assert joints is not None and joints[1] == pytest.approx(2 * 0.03 + 0.01, abs=1e-9)
    finally:
        inner.shutdown()
        arm_end.shutdown()


def test_the_tick_loop_shortens_the_gil_switch_interval_and_restores_it(rig: Rig) -> None:
    # Every send and recv of the tick lets go of the GIL; another thread of the process may
    # then keep it for a whole switch interval (5 ms by default) each time.
    import sys

    from cueflow_rt.arm.realtime import TICK_GIL_SWITCH_S

    before = sys.getswitchinterval()
    assert before > TICK_GIL_SWITCH_S  # the interpreter's default; otherwise this shows nothing
    bridge = rig.bridge
    bridge.configure()
    bridge.activate()
    seen: list[float] = []
    run_ticks(bridge, 5, on_tick=lambda _: seen.append(sys.getswitchinterval()))
    assert seen and all(s <= TICK_GIL_SWITCH_S for s in seen)
    assert sys.getswitchinterval() == before


def test_overlapping_tick_loops_keep_the_switch_interval_short_until_the_last_ends() -> None:
    # Two bridges ticking in two threads of one process: the first run() to end must not put
    # the 5 ms default back under the second.
    import sys

    from cueflow_rt.arm.realtime import TICK_GIL_SWITCH_S, short_gil_switch

    before = sys.getswitchinterval()
    first, second = short_gil_switch(), short_gil_switch()
    first.__enter__()
    second.__enter__()
    first.__exit__(None, None, None)  # the first loop ends while the second still runs
    assert sys.getswitchinterval() <= TICK_GIL_SWITCH_S
    second.__exit__(None, None, None)
    assert sys.getswitchinterval() == before
