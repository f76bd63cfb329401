"""Ruckig smoothing: the emitted command stream stays inside the position, velocity,
acceleration and jerk limits through random targets, chunk switches, stops and bad input.

Limits are checked on the emitted positions by finite differences, not on Ruckig's own velocity
and acceleration outputs alone: the first, second and third divided differences of a C2 motion
with piecewise-constant jerk are weighted averages of its velocity, acceleration and jerk, so
they may not exceed the limits. TOLERANCE allows for Ruckig's own numerical margins and float
rounding (measured worst excess: printed by the test).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt.arm.smoothing import N_DOF, SmoothedCommand, Smoother, SmootherStatus
from cueflow_rt.config import ArmProfile

TOLERANCE = 1e-6  # relative to each limit


def rest(profile: ArmProfile) -> npt.NDArray[np.float64]:
    return np.array([*profile.safety.rest_pose, profile.safety.rest_gripper_width])


def check_stream(smoother: Smoother, positions: npt.NDArray[np.float64]) -> dict[str, float]:
    """Worst ratio of each derivative to its limit over the stream (must stay <= 1)."""
    dt = smoother.dt
    v = np.diff(positions, axis=0) / dt
    a = np.diff(positions, n=2, axis=0) / dt**2
    j = np.diff(positions, n=3, axis=0) / dt**3
    span = smoother.max_position - smoother.min_position
    below = (smoother.min_position - positions) / span
    above = (positions - smoother.max_position) / span
    return {
        "position": float(max(below.max(), above.max(), 0.0)),
        "velocity": float(np.max(np.abs(v) / smoother.max_velocity)),
        "acceleration": float(np.max(np.abs(a) / smoother.max_acceleration)),
        "jerk": float(np.max(np.abs(j) / smoother.max_jerk)),
    }


def random_target(
    rng: np.random.Generator, smoother: Smoother, overshoot: float
) -> npt.NDArray[np.float64]:
    """Anywhere in the limits, sometimes beyond them (the smoother must clamp)."""
    span = smoother.max_position - smoother.min_position
    lo, hi = smoother.min_position - overshoot * span, smoother.max_position + overshoot * span
    target = rng.uniform(lo, hi)
    near_limit = rng.random(N_DOF) < 0.2  # press against a limit often
    side = np.where(rng.random(N_DOF) < 0.5, lo, hi)
    target[near_limit] = side[near_limit]
    return np.asarray(target, dtype=np.float64)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_targets_and_chunk_switches_stay_within_limits(
    profile: ArmProfile, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    smoother = Smoother(profile, rest(profile))
    positions = [smoother.position]
    statuses: list[SmootherStatus] = []
    target = random_target(rng, smoother, 0.1)
    stream_velocity = np.zeros(N_DOF)
    ticks_to_switch = 0
    stopped_until = -1
    for tick in range(4000):  # 20 s at 200 Hz
        if ticks_to_switch == 0:
            # A new chunk: a fresh target, sometimes streamed with a velocity, at random moments
            # (from every tick to every 0.4 s).
            target = random_target(rng, smoother, 0.1)
            stream_velocity = (
                rng.uniform(-1, 1, N_DOF) * smoother.max_velocity
                if rng.random() < 0.3
                else np.zeros(N_DOF)
            )
            ticks_to_switch = int(rng.integers(1, 80))
        ticks_to_switch -= 1
        if rng.random() < 0.002:
            smoother.stop()
            stopped_until = tick + int(rng.integers(5, 100))
        if tick == stopped_until:
            smoother.resume()
        if rng.random() < 0.005:
            command = smoother.update(np.full(N_DOF, np.nan))
        else:
            command = smoother.update(target, stream_velocity if stream_velocity.any() else None)
        positions.append(command.position)
        statuses.append(command.status)
        assert np.all(np.abs(command.velocity) <= smoother.max_velocity * (1 + TOLERANCE))
        assert np.all(np.abs(command.acceleration) <= smoother.max_acceleration * (1 + TOLERANCE))
    worst = check_stream(smoother, np.array(positions))
    print(f"\nseed {seed}: worst ratio to limit {worst}")
    for name, ratio in worst.items():
        assert ratio <= (TOLERANCE if name == "position" else 1 + TOLERANCE), name
    # The run exercised what it claims to.
    seen = set(statuses)
    assert SmootherStatus.MOVING in seen and SmootherStatus.TARGET_REJECTED in seen
    assert SmootherStatus.STOPPING in seen


def test_reaches_and_holds_a_target(profile: ArmProfile) -> None:
    smoother = Smoother(profile, rest(profile))
    target = np.array([0.5, 1.2, -1.0, 0.3, -0.4, 0.6, 0.05])
    commands = [smoother.update(target) for _ in range(600)]
    assert commands[0].status is SmootherStatus.MOVING
    assert commands[-1].status is SmootherStatus.REACHED
    np.testing.assert_allclose(commands[-1].position, target, atol=1e-9)
    np.testing.assert_allclose(commands[-1].velocity, 0.0, atol=1e-9)
    # Continuity from the start: the first command is one small step from rest.
    step = np.abs(commands[0].position - rest(profile))
    assert np.all(step <= smoother.max_velocity * smoother.dt)


def test_out_of_limit_targets_are_clamped(profile: ArmProfile) -> None:
    smoother = Smoother(profile, rest(profile))
    target = np.array([9.0, 1.0, -1.0, 0.0, 0.0, 0.0, 1.0])
    command = smoother.update(target)
    assert command.target_clamped
    assert command.target[0] == pytest.approx(smoother.max_position[0])
    assert command.target[6] == pytest.approx(profile.gripper.width_max)
    for _ in range(1500):
        command = smoother.update(target)
    np.testing.assert_allclose(command.position, command.target, atol=1e-9)


def test_non_finite_target_keeps_the_previous_one(profile: ArmProfile) -> None:
    smoother = Smoother(profile, rest(profile))
    good = np.array([0.3, 0.8, -0.8, 0.0, 0.0, 0.0, 0.02])
    smoother.update(good)
    for bad in (np.r_[good[:6], np.nan], np.r_[np.inf, good[1:]], good[:6]):
        command = smoother.update(bad)
        assert command.status is SmootherStatus.TARGET_REJECTED
        np.testing.assert_allclose(command.target, good)
        assert np.all(np.isfinite(command.position))


def test_stop_brakes_within_limits_then_holds(profile: ArmProfile) -> None:
    smoother = Smoother(profile, rest(profile))
    far = np.array([2.0, 2.5, -2.5, 1.5, 1.0, 1.8, 0.07])
    for _ in range(100):
        smoother.update(far)
    moving = np.abs(smoother.velocity)
    assert np.any(moving > 0.5 * smoother.max_velocity)
    smoother.stop()
    positions = [smoother.position]
    commands: list[SmoothedCommand] = []
    for _ in range(200):
        commands.append(smoother.update(far))  # the target is ignored while stopping
        positions.append(commands[-1].position)
    assert commands[0].status is SmootherStatus.STOPPING
    assert commands[-1].status is SmootherStatus.STOPPED
    np.testing.assert_allclose(commands[-1].velocity, 0.0, atol=1e-9)
    assert not np.allclose(
        commands[-1].position, np.clip(far, smoother.min_position, smoother.max_position)
    )
    worst = check_stream(smoother, np.array(positions))
    assert all(r <= 1 + TOLERANCE for k, r in worst.items() if k != "position")
    held = commands[-1].position
    smoother.resume()
    command = smoother.update(held)
    np.testing.assert_allclose(command.position, held, atol=1e-12)


def test_start_inside_the_margin_moves_inward_only(profile: ArmProfile) -> None:
    """The folded arm measures joint2 = joint3 = 0, inside their margins: no jump, no error."""
    smoother = Smoother(profile, np.zeros(N_DOF))
    target = rest(profile)
    positions = [smoother.position]
    for _ in range(300):
        command = smoother.update(target)
        assert command.status in (SmootherStatus.MOVING, SmootherStatus.REACHED)
        positions.append(command.position)
    p = np.array(positions)
    assert np.all(np.diff(p[:, 1]) >= -1e-12) and np.all(np.diff(p[:, 2]) <= 1e-12)
    np.testing.assert_allclose(p[-1], target, atol=1e-9)
    worst = check_stream(smoother, p)
    assert all(r <= 1 + TOLERANCE for k, r in worst.items() if k != "position")


def test_smoother_is_built_without_waypoint_capacity(profile: ArmProfile) -> None:
    smoother = Smoother(profile, rest(profile))
    assert smoother._otg.max_number_of_waypoints == 0
    assert list(smoother._input.intermediate_positions) == []


def test_a_held_target_with_a_velocity_ends_at_rest_not_drifting(profile: ArmProfile) -> None:
    """Ruckig keeps moving at the target velocity once it arrives; a target that stops
    changing must still be stopped at, even near a position limit."""
    smoother = Smoother(profile, rest(profile))
    target = smoother.max_position - 0.05
    push = smoother.max_velocity.copy()  # toward the upper limits
    positions = [smoother.position]
    for _ in range(1500):
        command = smoother.update(target, push)
        positions.append(command.position)
    assert command.status is SmootherStatus.REACHED
    np.testing.assert_allclose(command.position, target, atol=1e-9)
    worst = check_stream(smoother, np.array(positions))
    assert all(r <= (TOLERANCE if k == "position" else 1 + TOLERANCE) for k, r in worst.items())
