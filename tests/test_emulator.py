"""The emulator's CAN side on python-can's virtual bus: a host bus sends real frames (our
encoder) and records everything the emulator sends back, and the assertions decode it.

The emulator runs without its thread, one feedback period per ``Rig.run`` step on a clock the
test owns, so every count below is exact and nothing depends on how busy the machine is. (Its
own real-time thread is exercised by the bridge and piper-sdk tests.)
"""

from __future__ import annotations

import collections
import uuid
from collections.abc import Callable, Iterator, Mapping

import can
import numpy as np
import pytest

from cueflow_rt import _rust as r
from cueflow_rt.arm.emulator import FEEDBACK_HZ, PiperEmulator
from cueflow_rt.arm.emulator_dynamics import PiperDynamics
from cueflow_rt.arm.emulator_frames import HIGH_RATE_IDS, LOW_RATE_IDS, firmware_reply
from cueflow_rt.arm.fields import flags, number
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile

DT = 1.0 / FEEDBACK_HZ
Recorded = tuple[float, int, bytes]


class SteppedClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Rig:
    """The emulator stepped one feedback period at a time, and the host end of its bus: send our
    frames, record what comes back (with the stepped clock's time), read the arm state."""

    def __init__(self, profile: ArmProfile) -> None:
        channel = f"emu_{uuid.uuid4().hex[:10]}"
        self.clock = SteppedClock()
        self.emulator = PiperEmulator(
            can.Bus(interface="virtual", channel=channel), profile, clock=self.clock
        )
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.agg = r.ArmStateAggregator()
        self.received: list[Recorded] = []

    def send(self, can_id: int, fields: Mapping[str, object] | None = None) -> None:
        data = r.encode_frame(can_id, fields or {})
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def run(self, periods: int) -> None:
        for _ in range(periods):
            self.clock.t += DT
            self.emulator.step()
            while (msg := self.bus.recv(0.0)) is not None:
                t, data = self.clock(), bytes(msg.data)
                self.received.append((t, msg.arbitration_id, data))
                self.agg.feed(msg.arbitration_id, data, t)

    def state(self) -> r.ArmState:
        return self.agg.state(self.clock())

    def wait(self, check: Callable[[r.ArmState], bool], periods: int = 600) -> r.ArmState:
        for _ in range(periods):
            self.run(1)
            if check(state := self.state()):
                return state
        raise AssertionError(f"the emulator did not reach the expected state in {periods} periods")

    def close(self) -> None:
        self.bus.shutdown()
        self.emulator.bus.shutdown()


@pytest.fixture
def rig(emulated_profile: ArmProfile) -> Iterator[Rig]:
    rig = Rig(emulated_profile)
    try:
        yield rig
    finally:
        rig.close()


def ids_after(rig: Rig, t0: float) -> collections.Counter[int]:
    return collections.Counter(i for t, i, _ in rig.received if t >= t0)


def decoded(rig: Rig, can_id: int, t0: float = 0.0) -> list[r.Frame]:
    out = []
    for t, i, data in rig.received:
        if i == can_id and t >= t0:
            frame = r.decode_frame(i, data)
            assert isinstance(frame, r.Frame)
            out.append(frame)
    return out


def test_feedback_composition_matches_the_arm_rates(
    rig: Rig,
) -> None:
    rig.run(100)
    counts = ids_after(rig, 0.0)
    # Every 200 Hz ID once per period, every 40 Hz ID once per 5 periods: 3,040 frames per 200.
    assert [counts[i] for i in HIGH_RATE_IDS] == [100] * len(HIGH_RATE_IDS)
    assert [counts[i] for i in LOW_RATE_IDS] == [20] * len(LOW_RATE_IDS)
    assert rig.emulator.counters.ticks == 100
    assert rig.emulator.counters.feedback_sent == 1520 == len(rig.received)


def test_enable_bits_per_joint_and_disable_one_joint(
    rig: Rig,
) -> None:
    state = rig.wait(lambda s: all(e is False for e in s.enabled))
    rig.send(0x471, {"motor": 7, "action": "enable"})
    state = rig.wait(lambda s: s.all_enabled)
    rig.send(0x471, {"motor": 3, "action": "disable"})
    state = rig.wait(lambda s: s.enabled[2] is False)
    assert state.enabled == [True, True, False, True, True, True]
    ack = state.last_ack
    assert ack is not None and ack["command_low"] == 0x71


def test_joint_command_moves_the_arm_and_mode_shows_in_status(
    rig: Rig,
) -> None:
    rig.send(0x471, {"motor": 7, "action": "enable"})
    rig.wait(lambda s: s.all_enabled)
    goal = [0.3, 0.6, -0.5, 0.2, -0.1, 0.4]
    for can_id, data in r.encode_joint_command(goal, speed_percent=100):
        rig.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    state = rig.wait(
        lambda s: s.joints_rad is not None and np.allclose(s.joints_rad, goal, atol=2e-3)
    )
    assert state.status is not None
    assert (state.status["ctrl_mode"], state.status["mode_feed"]) == ("can_command", "j")
    assert state.end_pose is not None and state.end_pose[2] > 0.2  # flange raised, metres


def test_gripper_reads_zero_until_the_max_stroke_is_set(
    rig: Rig,
) -> None:
    rig.send(0x159, {"stroke_m": 0.05, "effort_nm": 1.0, "enable": "enable"})
    rig.run(60)
    t_config = rig.clock()
    grip = decoded(rig, 0x2A8)
    assert grip and all(number(f, "stroke_m") == 0.0 for f in grip)
    rig.send(0x47D, {"pendant_gain_percent": 100, "max_stroke_mm": 70, "pendant_friction": 1})
    rig.send(0x159, {"stroke_m": 0.05, "effort_nm": 1.0, "enable": "enable"})
    state = rig.wait(lambda s: s.gripper is not None and number(s.gripper, "stroke_m") > 0.049)
    assert state.gripper is not None and state.gripper["enabled"] is True
    assert number(decoded(rig, 0x2A8, t_config)[-1], "stroke_m") > 0.0


def test_firmware_version_comes_in_several_frames(
    rig: Rig,
) -> None:
    emulator = rig.emulator
    rig.send(0x4AF)
    state = rig.wait(lambda s: s.firmware is not None)
    assert str(state.firmware) == emulator.firmware == "S-V1.6-3"
    query = r.encode_frame(0x4AF, {})
    chunks = [data for _, i, data in rig.received if i == 0x4AF and data != query]
    assert chunks == [data for _, data in firmware_reply("S-V1.6-3")] and len(chunks) == 11


def test_configuration_is_written_and_read_back(
    rig: Rig,
) -> None:
    rig.send(
        0x474, {"motor": 2, "max_angle_rad": 3.0, "min_angle_rad": 0.1, "max_speed_radps": 1.5}
    )
    rig.send(0x475, {"motor": 2, "apply_acc": True, "max_acc_radps2": 4.0})
    rig.send(0x47A, {"levels": (1, 2, 3, 4, 5, 6)})
    rig.send(0x47D, {"pendant_gain_percent": 120, "max_stroke_mm": 100, "pendant_friction": 3})
    rig.send(0x472, {"motor": 2, "kind": "angle_and_speed"})
    rig.send(0x472, {"motor": 2, "kind": "acceleration"})
    rig.send(0x477, {"query": "crash_levels"})
    rig.send(0x477, {"query": "gripper_pendant"})
    state = rig.wait(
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


def test_a_setting_our_encoder_refuses_is_not_taken(rig: Rig) -> None:
    # Raw frames, past our encoder: a 52.8 rad/s max speed (0x474 takes 0-3) and a 17 % pendant
    # gain (0x47D takes 100-200). The emulator counts them as malformed, acks neither, and keeps
    # answering with what it had (it used to store the gain, then fail encoding the 0x47E reply).
    def send_raw(can_id: int, hexdata: str) -> None:
        data = bytes.fromhex(hexdata)
        rig.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    before = rig.emulator.dynamics.firmware_max_speed[0]
    send_raw(0x474, "01 05 DC FA 24 CE 40 00")
    send_raw(0x47D, "11 46 01 00 00 00 00 00")
    rig.send(0x472, {"motor": 1, "kind": "angle_and_speed"})
    rig.send(0x477, {"query": "gripper_pendant"})
    state = rig.wait(lambda s: s.motor_limits[0] is not None and s.gripper_pendant is not None)
    assert rig.emulator.counters.decode_errors == 2
    limits, pendant = state.motor_limits[0], state.gripper_pendant
    assert limits is not None and limits["max_speed_radps"] == pytest.approx(before)
    assert pendant is not None and pendant["pendant_gain_percent"] == 100
    assert pendant["max_stroke_mm"] == 0
    acked = {f["command_low"] for f in decoded(rig, 0x476)}
    assert not acked & {0x74, 0x7D}


def test_estop_descends_and_reset_drops_and_needs_two_enables(
    rig: Rig,
) -> None:
    emulator = rig.emulator
    rig.send(0x471, {"motor": 7, "action": "enable"})
    rig.wait(lambda s: s.all_enabled)
    rig.send(0x150, {"estop": "quick_stop"})
    rig.wait(lambda s: s.status is not None and s.status["arm_status"] == "emergency_stop")
    rig.send(0x150, {"estop": "resume"})
    rig.wait(lambda s: s.status is not None and s.status["arm_status"] == "normal")
    rig.wait(lambda s: not any(s.enabled))
    rig.send(0x471, {"motor": 7, "action": "enable"})
    rig.run(20)
    assert not any(rig.state().enabled)  # the first enable is swallowed
    rig.send(0x471, {"motor": 7, "action": "enable"})
    rig.wait(lambda s: s.all_enabled)
    assert emulator.counters.by_id[0x471] == 3  # one before the e-stop, two after the reset


def test_injected_faults_show_in_the_status_frame(
    rig: Rig,
) -> None:
    emulator = rig.emulator
    emulator.report_comm_error([1, 4])
    state = rig.wait(
        lambda s: s.status is not None and s.status["arm_status"] == "joint_comm_error"
    )
    assert state.status is not None
    assert flags(state.status, "comm_error") == (False, True, False, False, True, False)
    emulator.report_over_limit([5])
    state = rig.wait(
        lambda s: s.status is not None and s.status["arm_status"] == "target_over_limit"
    )
    assert state.status is not None and flags(state.status, "angle_limit")[5]
    emulator.clear_reported_faults()
    rig.wait(lambda s: s.status is not None and s.status["arm_status"] == "normal")
    emulator.inject_collision()
    rig.wait(lambda s: s.status is not None and s.status["arm_status"] == "collision")
    rig.wait(
        lambda s: s.driver_low[0] is not None and s.driver_low[0]["collision_protection"] is True
    )


def test_silent_drop_and_delay_faults(rig: Rig) -> None:
    emulator = rig.emulator
    rig.run(20)
    emulator.faults.silent = True
    t0, ticks0 = rig.clock() + DT / 2, emulator.counters.ticks
    rig.run(40)
    assert emulator.counters.ticks == ticks0 + 40  # still running, just not talking
    assert sum(ids_after(rig, t0).values()) == 0
    emulator.faults.silent = False

    emulator.faults.silent_ids = frozenset({0x2A5, 0x2A6, 0x2A7})
    t1 = rig.clock() + DT / 2
    rig.run(40)
    counts = ids_after(rig, t1)
    assert counts[0x2A5] == counts[0x2A6] == counts[0x2A7] == 0 and counts[0x2A1] == 40
    emulator.faults.silent_ids = frozenset()

    emulator.faults.drop_probability = 0.5
    t2, ticks = rig.clock() + DT / 2, emulator.counters.ticks
    rig.run(400)
    kept = ids_after(rig, t2)[0x2A1] / (emulator.counters.ticks - ticks)
    assert 0.4 < kept < 0.6  # binomial, 400 periods: 0.5 +- 0.025 (seeded: one fixed draw)
    emulator.faults.drop_probability = 0.0

    # Delay: the reply to a query comes behind the feedback of the 30 periods before it.
    emulator.faults.feedback_delay_s = 30 * DT
    rig.run(40)
    t3 = rig.clock() + DT / 2
    rig.send(0x4AF)
    rig.run(80)
    query = r.encode_frame(0x4AF, {})
    after = [i for t, i, d in rig.received if t >= t3 and d != query]
    assert after.count(0x4AF) == 11
    assert after[: after.index(0x4AF)].count(0x2A1) >= 29  # still in flight when it was asked


def test_a_limp_folded_arm_stays_at_rest_and_a_raised_one_falls(
    emulated_profile: ArmProfile,
) -> None:
    profile = emulated_profile
    kin = PiperKinematics(profile)
    folded = PiperDynamics(kin)  # the rest pose, never enabled
    folded.step(1.0)
    rest = np.asarray(profile.safety.rest_pose)
    assert np.abs(folded.q - rest).max() <= profile.safety.rest_tolerance
    assert abs(folded.q[4]) < 1e-6  # the wrist does not flop (geared joint's stiction)
    raised = PiperDynamics(kin, q0=[0.0, 1.2, -0.6, 0.0, 0.5, 0.0])
    raised.step(1.0)
    assert abs(raised.q[1] - 1.2) > 0.2  # the shoulder's gravity torque beats the stiction
