"""A link loss at full speed ends in a completed, controlled stop within the command timeout.

The stall guard brakes after its timeout; the brake is the smoother's jerk-limited halt within
the profile's smoothing limits. From a joint's full speed v (at zero acceleration) that takes
v/a + a/j when v >= a^2/j (the acceleration saturates), else 2 sqrt(v/j). The stop time is
computed from the profile's limits and measured on the smoother itself (Ruckig, one DoF at a
time, counted in command ticks), and the guard's timeout plus the slowest stop must fit in the
profile's command timeout.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cueflow_rt.arm.smoothing import N_DOF, Smoother, SmootherStatus
from cueflow_rt.bridge.policy_link import DEFAULT_STALL_TIMEOUT_S
from cueflow_rt.config import ArmProfile, load_arm_profile


def jerk_limited_stop_s(v: float, a: float, j: float) -> float:
    if v >= a * a / j:
        return v / a + a / j
    return 2.0 * math.sqrt(v / j)


def limits_of(profile: ArmProfile) -> list[tuple[float, float, float]]:
    lim, g = profile.limits, profile.gripper
    joints = list(zip(lim.velocity, lim.acceleration, lim.jerk, strict=True))
    return [*joints, (g.velocity, g.acceleration, g.jerk)]


def measured_stop_s(profile: ArmProfile, dof: int) -> float:
    """Drive ``dof`` alone across its range until it cruises at full speed, then stop(): the
    time from stop() to STOPPED, in ticks of the command period."""
    smoother = Smoother(profile, np.zeros(N_DOF))
    low, high = smoother.min_position.copy(), smoother.max_position.copy()
    start = (low + high) / 2
    start[dof] = low[dof]
    smoother.reset(start)
    target = start.copy()
    target[dof] = high[dof]
    vmax = smoother.max_velocity[dof]
    for _ in range(int(10 / smoother.dt)):
        if smoother.update(target).velocity[dof] >= vmax * (1 - 1e-9):
            break
    else:
        pytest.fail(f"DoF {dof} never reached its full speed {vmax}")
    smoother.stop()
    for tick in range(1, int(10 / smoother.dt)):
        if smoother.update(target).status is SmootherStatus.STOPPED:
            return tick * smoother.dt
    pytest.fail(f"DoF {dof} did not stop")


@pytest.mark.parametrize("name", ["piper", "piper_emulated"])
def test_a_stop_from_full_speed_fits_in_the_command_timeout(name: str) -> None:
    profile = load_arm_profile(name)
    dt = profile.rates.command_dt
    stops = []
    for dof, (v, a, j) in enumerate(limits_of(profile)):
        computed = jerk_limited_stop_s(v, a, j)
        assert measured_stop_s(profile, dof) == pytest.approx(computed, abs=2 * dt), dof
        stops.append(computed)
    # The guard notices within a tick of its timeout; the brake takes the slowest DoF's stop.
    worst = DEFAULT_STALL_TIMEOUT_S + dt + max(stops)
    assert worst <= profile.safety.command_timeout_s, (worst, stops)


def test_the_stop_time_formula() -> None:
    assert jerk_limited_stop_s(1.0, 2.5, 15.0) == pytest.approx(0.4 + 2.5 / 15)
    assert jerk_limited_stop_s(0.01, 2.5, 15.0) == pytest.approx(2 * math.sqrt(0.01 / 15))
