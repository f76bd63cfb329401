"""The emulator's dynamics core: tracking with rate limits, refused over-limit targets, the drop
when disabled or reset, the damped e-stop descent, and the gripper."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.emulator_dynamics import ArmStatus, PiperDynamics
from cueflow_rt.arm.kinematics import PiperKinematics

DT = 0.005  # the arm's 200 Hz
STRETCHED = np.array([0.0, 1.57, -1.35, 0.0, 0.0, 0.0])  # arm forward, roughly horizontal


@pytest.fixture(scope="module")
def kin() -> PiperKinematics:
    return PiperKinematics.from_profile("piper")


def enabled(
    kin: PiperKinematics, speed_percent: int = 50, q0: np.ndarray | None = None
) -> PiperDynamics:
    arm = PiperDynamics(kin, q0=q0)
    arm.set_motion_mode(True, speed_percent)
    arm.enable()
    return arm


def run(arm: PiperDynamics, seconds: float) -> list[np.ndarray]:
    return [arm.step(DT).q for _ in range(round(seconds / DT))]


def test_tracks_a_target_within_the_speed_and_acceleration_caps(kin: PiperKinematics) -> None:
    arm = enabled(kin, speed_percent=50)
    target = np.array([0.5, 1.2, -1.0, 0.3, -0.4, 0.6])
    assert arm.set_joint_target(target)
    qd = []
    for _ in range(400):
        state = arm.step(DT)
        qd.append(state.qd)
    assert state.target_reached and state.status is ArmStatus.NORMAL
    np.testing.assert_allclose(state.q, target, atol=2e-3)
    qd_arr = np.array(qd)
    v_cap = 3.0 * 0.5
    assert np.abs(qd_arr).max() <= v_cap + 1e-9
    assert np.abs(qd_arr).max() > 0.9 * v_cap  # the far joint did run at the cap
    accel = np.abs(np.diff(qd_arr, axis=0)) / DT
    assert accel.max() <= 5.0 + 1e-6


def test_speed_percent_caps_the_joint_speed(kin: PiperKinematics) -> None:
    peaks = {}
    for percent in (25, 100):
        arm = enabled(kin, speed_percent=percent)
        arm.set_joint_target([2.5, 0.04, -0.04, 0.0, 0.0, 0.0])
        peak = 0.0
        for _ in range(2000):
            state = arm.step(DT)
            peak = max(peak, abs(state.qd[0]))
            if state.target_reached:
                break
        assert state.target_reached
        peaks[percent] = peak
    assert 0.7 <= peaks[25] <= 0.75 + 1e-9  # 25 % of 3 rad/s, reached on a 2.5 rad move
    assert 2.5 < peaks[100] <= 3.0 + 1e-9


def test_commands_need_can_control_and_enabled_joints(kin: PiperKinematics) -> None:
    arm = PiperDynamics(kin)
    start = arm.q.copy()
    assert not arm.set_joint_target([0.5, 1.0, -1.0, 0.0, 0.0, 0.0])  # no 0x151 yet
    arm.set_motion_mode(True, 50)
    assert arm.set_joint_target([0.5, 1.0, -1.0, 0.0, 0.0, 0.0])
    run(arm, 0.5)
    # Not enabled: the target is stored but nothing drives the joints (they only sag).
    assert abs(arm.q[0] - start[0]) < 1e-9


def test_over_limit_target_is_refused_whole_with_flags(kin: PiperKinematics) -> None:
    arm = enabled(kin)
    arm.set_joint_target([0.3, 1.0, -1.0, 0.0, 0.0, 0.0])
    run(arm, 1.0)
    held = arm.q.copy()
    assert not arm.set_joint_target([0.8, 1.0, -1.0, 0.0, 1.5, 0.0])  # joint5 beyond 70 deg
    state = arm.step(DT)
    assert state.status is ArmStatus.TARGET_OVER_LIMIT
    assert state.angle_limit_flags == (False, False, False, False, True, False)
    run(arm, 0.5)
    np.testing.assert_allclose(arm.q, held, atol=1e-3)  # kept the previous target
    np.testing.assert_allclose(arm.q, [0.3, 1.0, -1.0, 0.0, 0.0, 0.0], atol=1e-6)
    assert not arm.set_joint_target([np.nan, 1.0, -1.0, 0.0, 0.0, 0.0])
    assert arm.set_joint_target([0.4, 1.0, -1.0, 0.0, 0.0, 0.0])  # a valid one clears it
    assert arm.step(DT).status is ArmStatus.NORMAL


def test_disabled_arm_drops_under_gravity(kin: PiperKinematics) -> None:
    arm = enabled(kin, q0=STRETCHED)
    run(arm, 0.2)
    np.testing.assert_allclose(arm.q, STRETCHED, atol=1e-6)  # enabled: it holds
    energy_before = arm.potential_energy(arm.q)
    arm.disable()
    path = run(arm, 0.3)
    moved = np.abs(path[-1] - STRETCHED)
    assert moved[1] > 0.2  # the shoulder falls fast
    assert arm.potential_energy(arm.q) < energy_before - 0.5  # J of potential energy lost
    assert not any(arm.state().joint_enabled)


def test_estop_is_a_slow_damped_descent(kin: PiperKinematics) -> None:
    dropped = enabled(kin, q0=STRETCHED)
    dropped.disable()
    run(dropped, 0.5)
    arm = enabled(kin, q0=STRETCHED)
    arm.emergency_stop()
    qd = [arm.step(DT).qd for _ in range(round(0.5 / DT))]
    assert arm.state().status is ArmStatus.EMERGENCY_STOP
    descended = np.abs(arm.q - STRETCHED)
    assert 0.0 < descended[1] < 0.1 * abs(dropped.q[1] - STRETCHED[1])
    assert np.abs(np.array(qd)).max() < 0.2  # rad/s: sinks, never falls
    assert arm.potential_energy(arm.q) < arm.potential_energy(STRETCHED)
    assert not arm.set_joint_target([0.0, 1.0, -1.0, 0.0, 0.0, 0.0])  # no tracking in e-stop


def test_reset_drops_the_arm_and_needs_two_enables(kin: PiperKinematics) -> None:
    arm = enabled(kin, q0=STRETCHED)
    arm.emergency_stop()
    run(arm, 0.1)
    arm.reset()
    state = arm.step(DT)
    assert state.status is ArmStatus.NORMAL and not any(state.joint_enabled)
    assert not state.can_control
    run(arm, 0.2)
    assert arm.q[1] - STRETCHED[1] > 0.05  # it fell
    arm.enable()
    assert not any(arm.state().joint_enabled)  # the first enable after a reset does nothing
    arm.enable()
    assert all(arm.state().joint_enabled)
    fallen = arm.q.copy()
    run(arm, 0.2)
    np.testing.assert_allclose(arm.q, fallen, atol=1e-6)  # enabled again: holds where it is


def test_collision_stops_tracking(kin: PiperKinematics) -> None:
    arm = enabled(kin)
    arm.set_joint_target([1.5, 0.04, -0.04, 0.0, 0.0, 0.0])
    run(arm, 0.3)
    arm.inject_collision()
    before = arm.q[0]
    run(arm, 0.5)
    assert arm.state().status is ArmStatus.COLLISION
    assert abs(arm.q[0] - before) < 0.05  # damped, not still driving to 1.5


def test_gripper_reads_zero_until_stroke_configured_and_stops_on_an_object(
    kin: PiperKinematics,
) -> None:
    arm = PiperDynamics(kin, gripper_width=0.0)
    arm.set_gripper(0.06, 1.0, enabled=True)
    run(arm, 1.0)
    state = arm.state()
    assert state.gripper_width == pytest.approx(0.06)
    assert state.gripper_feedback == 0.0  # as the real arm before 0x47D
    arm.configure_gripper_stroke(70)
    assert arm.state().gripper_feedback == pytest.approx(0.06)
    arm.object_width = 0.02
    arm.set_gripper(0.0, 1.0, enabled=True)
    widths = [arm.step(DT).gripper_width for _ in range(200)]
    assert widths[-1] == pytest.approx(0.02)
    speeds = np.abs(np.diff(widths)) / DT
    assert speeds.max() <= arm.params.gripper_speed + 1e-9
    arm.set_gripper(0.07, 1.0, enabled=False)  # disabled: the command is ignored
    run(arm, 0.2)
    assert arm.state().gripper_width == pytest.approx(0.02)


def test_one_long_step_matches_many_short_ones(kin: PiperKinematics) -> None:
    """step(dt) substeps internally, so the simulator can step coarsely."""
    coarse, fine = enabled(kin, q0=STRETCHED), enabled(kin, q0=STRETCHED)
    for arm in (coarse, fine):
        arm.set_joint_target([0.4, 1.3, -1.2, 0.2, 0.1, 0.3])
    for _ in range(20):
        coarse.step(0.05)
    for _ in range(1000):
        fine.step(0.001)
    np.testing.assert_allclose(coarse.q, fine.q, atol=1e-3)
    assert coarse.time == pytest.approx(fine.time)
    with pytest.raises(ValueError):
        coarse.step(0.0)


def test_holding_against_gravity_shows_in_effort_and_end_pose(kin: PiperKinematics) -> None:
    arm = enabled(kin, q0=STRETCHED)
    state = arm.step(DT)
    gravity, _ = arm.gravity_and_inertia(STRETCHED)
    assert abs(gravity[1]) > 1.0  # the horizontal arm loads the shoulder
    np.testing.assert_allclose(state.effort, -gravity, atol=1e-6)  # the servo carries it
    xyz, _ = state.flange_xyz, state.flange_rpy
    np.testing.assert_allclose(xyz, kin.flange_pose(state.q)[:3, 3])
    arm.disable()
    assert np.all(arm.step(DT).effort == 0.0)  # limp: no motor torque


def test_gripper_effort_reads_the_grip_only_while_squeezing(kin: PiperKinematics) -> None:
    arm = PiperDynamics(kin, gripper_width=0.05)
    arm.object_width = 0.03
    arm.set_gripper(0.0, 1.5, enabled=True)
    assert arm.step(DT).gripper_effort == 0.0  # still closing
    run(arm, 0.5)
    assert arm.state().gripper_effort == pytest.approx(1.5)
    arm.object_width = None  # the object slipped out: the jaws close on nothing
    run(arm, 0.5)
    state = arm.state()
    assert state.gripper_width == pytest.approx(0.0) and state.gripper_effort == 0.0
