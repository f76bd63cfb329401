"""The emulator's CAN side on python-can's virtual bus: a host bus sends real frames (our
encoder), a recorder captures everything on the bus, and the assertions decode what came back.

Rates are checked as frame ratios and per-tick composition, not against the wall clock.
"""

from __future__ import annotations

import collections
import time
import uuid
from collections.abc import Callable, Iterator, Mapping

import can
import numpy as np
import pytest

from cueflow_rt import _rust as r
from cueflow_rt.arm.can_bus import BusRecorder
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.emulator_frames import HIGH_RATE_IDS, LOW_RATE_IDS, firmware_reply
from cueflow_rt.arm.fields import flags, number
from cueflow_rt.config import ArmProfile, load_arm_profile


@pytest.fixture(scope="module")
def profile() -> ArmProfile:
    return load_arm_profile("piper_emulated")


class Host:
    """The host end of the bus: send our frames, read the arm state back."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.agg = r.ArmStateAggregator()

    def send(self, can_id: int, fields: Mapping[str, object] | None = None) -> None:
        data = r.encode_frame(can_id, fields or {})
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.bus.recv(0.005)
            while msg is not None:
                self.agg.feed(msg.arbitration_id, bytes(msg.data), time.monotonic())
                msg = self.bus.recv(0.0)

    def wait(self, check: Callable[[r.ArmState], bool], timeout: float = 3.0) -> r.ArmState:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump(0.01)
            state = self.agg.state(time.monotonic())
            if check(state):
                return state
        raise AssertionError("the emulator did not reach the expected state")


@pytest.fixture
def rig(profile: ArmProfile) -> Iterator[tuple[PiperEmulator, Host, BusRecorder]]:
    channel = f"emu_{uuid.uuid4().hex[:10]}"
    emulator = PiperEmulator(can.Bus(interface="virtual", channel=channel), profile)
    host = Host(channel)
    recorder = BusRecorder(can.Bus(interface="virtual", channel=channel))
    emulator.start()
    try:
        yield emulator, host, recorder
    finally:
        emulator.stop()
        assert emulator.error is None
        recorder.close()
        host.bus.shutdown()
        emulator.bus.shutdown()


def ids_after(recorder: BusRecorder, t0: float) -> collections.Counter[int]:
    return collections.Counter(i for t, i, _ in recorder.frames() if t >= t0)


def decoded(recorder: BusRecorder, can_id: int, t0: float = 0.0) -> list[r.Frame]:
    out = []
    for t, i, data in recorder.frames():
        if i == can_id and t >= t0:
            frame = r.decode_frame(i, data)
            assert isinstance(frame, r.Frame)
            out.append(frame)
    return out


def test_feedback_composition_matches_the_arm_rates(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    emulator, host, recorder = rig
    host.pump(0.5)
    counts = ids_after(recorder, 0.0)
    high = [counts[i] for i in HIGH_RATE_IDS]
    low = [counts[i] for i in LOW_RATE_IDS]
    # Every 200 Hz ID once per tick, every 40 Hz ID once per 5 ticks: 3,040 frames per 200 ticks.
    assert max(high) - min(high) <= 1 and min(high) >= 50
    assert max(low) - min(low) <= 1
    assert abs(np.mean(high) / np.mean(low) - 5.0) < 0.5
    assert emulator.counters.feedback_sent == pytest.approx(
        emulator.counters.ticks * 15.2, rel=0.05
    )


def test_enable_bits_per_joint_and_disable_one_joint(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    _, host, _ = rig
    state = host.wait(lambda s: all(e is False for e in s.enabled))
    host.send(0x471, {"motor": 7, "action": "enable"})
    state = host.wait(lambda s: s.all_enabled)
    host.send(0x471, {"motor": 3, "action": "disable"})
    state = host.wait(lambda s: s.enabled[2] is False)
    assert state.enabled == [True, True, False, True, True, True]
    ack = state.last_ack
    assert ack is not None and ack["command_low"] == 0x71


def test_joint_command_moves_the_arm_and_mode_shows_in_status(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    _, host, _ = rig
    host.send(0x471, {"motor": 7, "action": "enable"})
    host.wait(lambda s: s.all_enabled)
    goal = [0.3, 0.6, -0.5, 0.2, -0.1, 0.4]
    for can_id, data in r.encode_joint_command(goal, speed_percent=100):
        host.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    state = host.wait(
        lambda s: s.joints_rad is not None and np.allclose(s.joints_rad, goal, atol=2e-3)
    )
    assert state.status is not None
    assert (state.status["ctrl_mode"], state.status["mode_feed"]) == ("can_command", "j")
    assert state.end_pose is not None and state.end_pose[2] > 0.2  # flange raised, metres


def test_gripper_reads_zero_until_the_max_stroke_is_set(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    _, host, recorder = rig
    host.send(0x159, {"stroke_m": 0.05, "effort_nm": 1.0, "enable": "enable"})
    host.pump(0.3)
    t_config = time.monotonic()
    grip = decoded(recorder, 0x2A8)
    assert grip and all(number(f, "stroke_m") == 0.0 for f in grip)
    host.send(0x47D, {"pendant_gain_percent": 100, "max_stroke_mm": 70, "pendant_friction": 1})
    host.send(0x159, {"stroke_m": 0.05, "effort_nm": 1.0, "enable": "enable"})
    state = host.wait(lambda s: s.gripper is not None and number(s.gripper, "stroke_m") > 0.049)
    assert state.gripper is not None and state.gripper["enabled"] is True
    assert number(decoded(recorder, 0x2A8, t_config)[-1], "stroke_m") > 0.0


def test_firmware_version_comes_in_several_frames(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    emulator, host, recorder = rig
    host.send(0x4AF)
    state = host.wait(lambda s: s.firmware is not None)
    assert str(state.firmware) == emulator.firmware == "S-V1.6-3"
    query = r.encode_frame(0x4AF, {})
    chunks = [data for _, i, data in recorder.frames() if i == 0x4AF and data != query]
    assert chunks == [data for _, data in firmware_reply("S-V1.6-3")] and len(chunks) == 11


def test_configuration_is_written_and_read_back(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    _, host, _ = rig
    host.send(
        0x474, {"motor": 2, "max_angle_rad": 3.0, "min_angle_rad": 0.1, "max_speed_radps": 1.5}
    )
    host.send(0x475, {"motor": 2, "apply_acc": True, "max_acc_radps2": 4.0})
    host.send(0x47A, {"levels": (1, 2, 3, 4, 5, 6)})
    host.send(0x47D, {"pendant_gain_percent": 120, "max_stroke_mm": 100, "pendant_friction": 3})
    host.send(0x472, {"motor": 2, "kind": "angle_and_speed"})
    host.send(0x472, {"motor": 2, "kind": "acceleration"})
    host.send(0x477, {"query": "crash_levels"})
    host.send(0x477, {"query": "gripper_pendant"})
    state = host.wait(
        lambda s: (
            s.motor_limits[1] is not None
            and s.motor_acc_limits[1] is not None
            and s.crash_levels is not None
            and s.gripper_pendant is not None
        )
    )
    limits, acc = state.motor_limits[1], state.motor_acc_limits[1]
    assert limits is not None and acc is not None
    assert limits["max_angle_rad"] == pytest.approx(3.0, abs=1e-3)  # 0.1 deg steps
    assert limits["min_angle_rad"] == pytest.approx(0.1, abs=1e-3)
    assert limits["max_speed_radps"] == pytest.approx(1.5)
    assert acc["max_acc_radps2"] == pytest.approx(4.0)
    assert state.crash_levels is not None and state.crash_levels["levels"] == (1, 2, 3, 4, 5, 6)
    assert state.gripper_pendant is not None
    assert state.gripper_pendant["max_stroke_mm"] == 100
    assert state.motor_limits[0] is None  # only what was asked for is answered


def test_estop_descends_and_reset_drops_and_needs_two_enables(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    emulator, host, _ = rig
    host.send(0x471, {"motor": 7, "action": "enable"})
    host.wait(lambda s: s.all_enabled)
    host.send(0x150, {"estop": "quick_stop"})
    host.wait(lambda s: s.status is not None and s.status["arm_status"] == "emergency_stop")
    host.send(0x150, {"estop": "resume"})
    host.wait(lambda s: s.status is not None and s.status["arm_status"] == "normal")
    host.wait(lambda s: not any(s.enabled))
    host.send(0x471, {"motor": 7, "action": "enable"})
    host.pump(0.1)
    assert not any(host.agg.state(time.monotonic()).enabled)  # the first enable is swallowed
    host.send(0x471, {"motor": 7, "action": "enable"})
    host.wait(lambda s: s.all_enabled)
    assert emulator.counters.by_id[0x471] == 3  # one before the e-stop, two after the reset


def test_injected_faults_show_in_the_status_frame(
    rig: tuple[PiperEmulator, Host, BusRecorder],
) -> None:
    emulator, host, _ = rig
    emulator.report_comm_error([1, 4])
    state = host.wait(
        lambda s: s.status is not None and s.status["arm_status"] == "joint_comm_error"
    )
    assert state.status is not None
    assert flags(state.status, "comm_error") == (False, True, False, False, True, False)
    emulator.report_over_limit([5])
    state = host.wait(
        lambda s: s.status is not None and s.status["arm_status"] == "target_over_limit"
    )
    assert state.status is not None and flags(state.status, "angle_limit")[5]
    emulator.clear_reported_faults()
    host.wait(lambda s: s.status is not None and s.status["arm_status"] == "normal")
    emulator.inject_collision()
    host.wait(lambda s: s.status is not None and s.status["arm_status"] == "collision")
    host.wait(
        lambda s: s.driver_low[0] is not None and s.driver_low[0]["collision_protection"] is True
    )


def test_silent_drop_and_delay_faults(rig: tuple[PiperEmulator, Host, BusRecorder]) -> None:
    emulator, host, recorder = rig
    host.pump(0.1)
    emulator.faults.silent = True
    host.pump(0.05)  # let frames in flight land
    t0 = time.monotonic()
    ticks0 = emulator.counters.ticks
    host.pump(0.2)
    assert emulator.counters.ticks > ticks0 + 10  # still running, just not talking
    assert sum(ids_after(recorder, t0).values()) == 0
    emulator.faults.silent = False

    emulator.faults.silent_ids = frozenset({0x2A5, 0x2A6, 0x2A7})
    host.pump(0.05)
    t1 = time.monotonic()
    host.pump(0.2)
    counts = ids_after(recorder, t1)
    assert counts[0x2A5] == counts[0x2A6] == counts[0x2A7] == 0 and counts[0x2A1] > 10
    emulator.faults.silent_ids = frozenset()

    emulator.faults.drop_probability = 0.5
    host.pump(0.05)
    t2, ticks = time.monotonic(), emulator.counters.ticks
    host.pump(0.4)
    kept = ids_after(recorder, t2)[0x2A1] / (emulator.counters.ticks - ticks)
    assert 0.3 < kept < 0.7  # binomial, ~80 ticks: 0.5 +- 0.06
    emulator.faults.drop_probability = 0.0

    # Delay: the reply to a query comes behind the feedback of the delay window before it.
    emulator.faults.feedback_delay_s = 0.15
    host.pump(0.2)
    t3 = time.monotonic()
    host.send(0x4AF)
    host.pump(0.4)
    query = r.encode_frame(0x4AF, {})
    after = [i for t, i, d in recorder.frames() if t >= t3 and d != query]
    assert after.count(0x4AF) == 11
    assert after[: after.index(0x4AF)].count(0x2A1) >= 10  # ~30 ticks were still in flight


def test_a_limp_folded_arm_stays_at_rest_and_a_raised_one_falls(profile: ArmProfile) -> None:
    from cueflow_rt.arm.emulator_dynamics import PiperDynamics
    from cueflow_rt.arm.kinematics import PiperKinematics

    kin = PiperKinematics(profile)
    folded = PiperDynamics(kin)  # the rest pose, never enabled
    folded.step(1.0)
    rest = np.asarray(profile.safety.rest_pose)
    assert np.abs(folded.q - rest).max() <= profile.safety.rest_tolerance
    assert abs(folded.q[4]) < 1e-6  # the wrist does not flop (geared joint's stiction)
    raised = PiperDynamics(kin, q0=[0.0, 1.2, -0.6, 0.0, 0.5, 0.0])
    raised.step(1.0)
    assert abs(raised.q[1] - 1.2) > 0.2  # the shoulder's gravity torque beats the stiction
