"""The bridge's fault step on its own: plain inputs in, the verdict out, no bus and no clock.

The PiPER profile's tiers: no_fresh_chunk holds, feedback_stale and bus_off e-stop, a stop
signal holds for hold_then_estop_s (1 s) and then e-stops, and five failed sends in a row
e-stop.
"""

from __future__ import annotations

import dataclasses

import pytest

from cueflow_rt.arm.errors import BusOffError, CanSendError, SafetyStopError
from cueflow_rt.arm.fault_state import (
    ESTOP_RESENDS,
    FaultInputs,
    FaultState,
    clear_faults,
    confirm_estop,
    enter_estop,
    estop_done,
    estop_send_result,
    latch,
    send_failed,
    send_succeeded,
    step_faults,
)
from cueflow_rt.arm.safety import Fault
from cueflow_rt.config import SafetySettings, load_arm_profile

QUIET = FaultInputs(
    now=0.0,
    feedback_stale=False,
    status=None,
    drivers=None,
    no_fresh_chunk=False,
    bus_off=False,
    bus_off_frames=0,
    target_rejected=False,
)


@pytest.fixture(scope="module")
def safety() -> SafetySettings:
    return load_arm_profile("piper").safety


def at(now: float, **changes: object) -> FaultInputs:
    return dataclasses.replace(QUIET, now=now, **changes)  # type: ignore[arg-type]


def test_nothing_observed_is_no_fault(safety: SafetySettings) -> None:
    state = FaultState()
    verdict = step_faults(state, QUIET, safety)
    assert verdict.conditions == frozenset() and verdict.new == frozenset()
    assert verdict.estop is None and not verdict.hold


def test_hold_tier_holds_and_counts_each_start_once(safety: SafetySettings) -> None:
    state = FaultState()
    for k in range(3):
        verdict = step_faults(state, at(0.005 * k, no_fresh_chunk=True), safety)
        assert verdict.hold and verdict.estop is None
        assert verdict.new == (frozenset({Fault.NO_FRESH_CHUNK}) if k == 0 else frozenset())
    step_faults(state, at(0.02), safety)  # the chunk came: gone, and no hold
    step_faults(state, at(0.025, no_fresh_chunk=True), safety)  # started again
    assert state.counts[Fault.NO_FRESH_CHUNK] == 2
    assert [t for t, f in state.log if f is Fault.NO_FRESH_CHUNK] == [0.0, 0.025]


def test_estop_tier_escalates_at_once(safety: SafetySettings) -> None:
    verdict = step_faults(FaultState(), at(0.0, feedback_stale=True), safety)
    assert verdict.estop is Fault.FEEDBACK_STALE


def test_hold_then_estop_escalates_when_its_grace_time_ends(safety: SafetySettings) -> None:
    state = FaultState()
    latch(state, Fault.SIGNAL)
    grace = safety.hold_then_estop_s
    first = step_faults(state, at(10.0), safety)
    assert first.hold and first.estop is None and state.estop_deadline == 10.0 + grace
    assert step_faults(state, at(10.0 + grace / 2), safety).estop is None
    assert step_faults(state, at(10.0 + grace), safety).estop is Fault.SIGNAL


def test_bus_off_frames_latch_until_the_reset(safety: SafetySettings) -> None:
    state = FaultState()
    first = step_faults(state, at(0.0, bus_off_frames=1), safety)
    assert first.estop is Fault.BUS_OFF
    # The bus is back and no new bus-off frame came: still latched.
    assert Fault.BUS_OFF in step_faults(state, at(0.005, bus_off_frames=1), safety).conditions
    clear_faults(state, bus_off_frames=1)
    assert step_faults(state, at(0.01, bus_off_frames=1), safety).conditions == frozenset()
    assert state.counts[Fault.BUS_OFF] == 1  # the reset keeps the history


def test_failed_sends_hold_then_estop_after_the_limit(safety: SafetySettings) -> None:
    state = FaultState()
    limit = safety.max_consecutive_send_failures
    for k in range(limit):
        send_failed(state, OSError("no buffer space"), bus_off=False)
        verdict = step_faults(state, at(0.005 * k), safety)
        assert Fault.SEND_ERROR in verdict.conditions and verdict.hold
        assert isinstance(state.last_error, CanSendError)
    assert verdict.estop is Fault.REPEATED_SEND_FAILURES
    enter_estop(state, verdict.estop)
    assert isinstance(state.last_error, CanSendError) and f"{limit} CAN sends" in str(
        state.last_error
    )
    send_succeeded(state)
    assert state.send_failures == 0 and not state.last_send_failed


def test_a_send_refused_for_bus_off_latches_it(safety: SafetySettings) -> None:
    state = FaultState()
    send_failed(state, OSError("bus-off"), bus_off=True)
    assert isinstance(state.last_error, BusOffError)
    assert step_faults(state, at(0.0), safety).estop is Fault.BUS_OFF


def test_estop_delivery_ends_when_confirmed_or_resent_enough() -> None:
    state = FaultState()
    enter_estop(state, Fault.ARM_COLLISION)
    assert isinstance(state.last_error, SafetyStopError) and state.stop_fault is Fault.ARM_COLLISION
    for _ in range(ESTOP_RESENDS - 1):
        estop_send_result(state, delivered=False)
    assert not estop_done(state)
    estop_send_result(state, delivered=False)
    assert estop_done(state)  # tried ESTOP_RESENDS times on a failing bus
    enter_estop(state, None)  # the operator's: the error stays as it was, the count restarts
    assert isinstance(state.last_error, SafetyStopError) and not estop_done(state)
    confirm_estop(state)
    assert estop_done(state)
