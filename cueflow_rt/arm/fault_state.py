"""The bridge's fault bookkeeping as plain data: one :class:`FaultState`, one :func:`step_faults`
per active tick (as Ruckig takes an input and fills an output each cycle), and the few lifecycle
transitions (a send's outcome, entering the e-stop, its delivery, the reset) as named functions
beside it.

The tick gathers what it observed (:class:`FaultInputs`: stale feedback, what the arm and its
drivers report, the command timeout, bus-off, a refused target) and :func:`step_faults` turns
that into the faults present, the ones that started, and the verdict (:class:`FaultStep`): an
e-stop now (an ``estop``-tier fault, or a ``hold_then_estop`` grace time run out) or a hold.
Nothing here touches the bus: the bridge does what the verdict says.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from dataclasses import dataclass, field

from cueflow_rt.arm.errors import BridgeError, BusOffError, CanSendError, SafetyStopError
from cueflow_rt.arm.safety import Fault, arm_status_faults, driver_faults, reaction_for
from cueflow_rt.config import FaultReaction, SafetySettings

__all__ = [
    "ESTOP_RESENDS",
    "FaultInputs",
    "FaultState",
    "FaultStep",
    "clear_faults",
    "confirm_estop",
    "enter_estop",
    "estop_done",
    "estop_send_result",
    "flag_rejected_frame",
    "latch",
    "note_faults",
    "send_failed",
    "send_succeeded",
    "step_faults",
]

ESTOP_RESENDS = 20  # e-stop frames sent until the arm's status confirms it
_HOLDING = (FaultReaction.HOLD, FaultReaction.HOLD_THEN_ESTOP)


@dataclass(slots=True)
class FaultState:
    """Everything the bridge remembers about faults between ticks."""

    faults: frozenset[Fault] = frozenset()  # conditions present at the last tick
    counts: collections.Counter[Fault] = field(default_factory=collections.Counter)
    log: collections.deque[tuple[float, Fault]] = field(
        default_factory=lambda: collections.deque(maxlen=1000)
    )
    latched: set[Fault] = field(default_factory=set)  # conditions that stay until the reset
    estop_deadline: float | None = None  # when a hold_then_estop fault's grace time ends
    estop_deadline_fault: Fault | None = None
    send_failures: int = 0  # consecutive
    last_send_failed: bool = False
    status_faults: frozenset[Fault] = frozenset()  # from the latest 0x2A1
    driver_faults: frozenset[Fault] = frozenset()  # from the latest 0x261-0x266
    bus_off_frames_seen: int = 0
    stop_fault: Fault | None = None  # what e-stopped the arm
    last_error: BridgeError | None = None  # the typed error of that e-stop, or of a send
    estop_attempts: int = 0  # e-stop frames tried since the e-stop began
    estop_delivered: int = 0  # ... and put on the bus
    estop_confirmed: bool = False  # the arm's status reports the e-stop


@dataclass(frozen=True, slots=True)
class FaultInputs:
    """What one active tick observed."""

    now: float
    feedback_stale: bool  # no joint feedback, or older than feedback_stale_timeout_s
    status: bytes | None  # a 0x2A1 that changed since the last tick, else None
    drivers: Mapping[int, bytes] | None  # the driver frames, when one changed, else None
    no_fresh_chunk: bool  # past the command timeout
    bus_off: bool  # the bus is off now
    bus_off_frames: int  # bus-off error frames seen so far
    target_rejected: bool  # the queue's goal may not be followed


@dataclass(frozen=True, slots=True)
class FaultStep:
    """The verdict of one tick."""

    conditions: frozenset[Fault]  # present this tick
    new: frozenset[Fault]  # started this tick
    estop: Fault | None  # e-stop now, for this fault
    hold: bool  # a hold-tier fault is present: brake and hold, powered


def step_faults(state: FaultState, seen: FaultInputs, safety: SafetySettings) -> FaultStep:
    """The tick's fault update: the conditions present, the faults that started, and what to do."""
    conditions = set(state.latched)
    if seen.feedback_stale:
        conditions.add(Fault.FEEDBACK_STALE)
    conditions |= _arm_faults(state, seen)
    if seen.no_fresh_chunk:
        conditions.add(Fault.NO_FRESH_CHUNK)
    if seen.bus_off or seen.bus_off_frames > state.bus_off_frames_seen:
        state.bus_off_frames_seen = seen.bus_off_frames
        state.latched.add(Fault.BUS_OFF)
        conditions.add(Fault.BUS_OFF)
    if state.last_send_failed:
        conditions.add(Fault.SEND_ERROR)
    if state.send_failures >= safety.max_consecutive_send_failures:
        conditions.add(Fault.REPEATED_SEND_FAILURES)
    if seen.target_rejected:
        conditions.add(Fault.TARGET_REJECTED)

    present = frozenset(conditions)
    new = note_faults(state, present, seen.now, safety)
    reactions = safety.fault_reactions
    hold = any(reaction_for(reactions, f) in _HOLDING for f in present)
    return FaultStep(present, new, _escalation(state, present, seen.now, safety), hold)


def note_faults(
    state: FaultState, conditions: frozenset[Fault], now: float, safety: SafetySettings
) -> frozenset[Fault]:
    """Make ``conditions`` the faults present; count and log the new ones, and start the grace
    time of a new ``hold_then_estop`` one (the earliest deadline wins). Returns the new ones."""
    new = conditions - state.faults
    state.faults = conditions
    for fault in new:
        state.counts[fault] += 1
        state.log.append((now, fault))
        if reaction_for(safety.fault_reactions, fault) is FaultReaction.HOLD_THEN_ESTOP:
            deadline = now + safety.hold_then_estop_s
            if state.estop_deadline is None or deadline < state.estop_deadline:
                state.estop_deadline, state.estop_deadline_fault = deadline, fault
    return new


def flag_rejected_frame(state: FaultState) -> None:
    """A command the last check refused to put on the bus: present this tick (the tick's own
    update already counted what started)."""
    state.faults = state.faults | {Fault.TARGET_REJECTED}


def latch(state: FaultState, fault: Fault) -> None:
    """A condition that stays until the reset (a stop signal, an exception in user code)."""
    state.latched.add(fault)


def send_succeeded(state: FaultState) -> None:
    state.last_send_failed = False
    state.send_failures = 0


def send_failed(state: FaultState, exc: BaseException, *, bus_off: bool) -> None:
    """A command frame the bus refused; ``bus_off``: because the bus is off (latched)."""
    state.last_send_failed = True
    state.send_failures += 1
    if bus_off:
        state.latched.add(Fault.BUS_OFF)
        state.last_error = BusOffError(f"CAN bus-off while sending: {exc}")
    else:
        state.last_error = CanSendError(
            f"CAN send failed ({state.send_failures} in a row): {exc}; the arm holds its "
            "last target and the bridge retries every tick"
        )


def enter_estop(state: FaultState, fault: Fault | None) -> None:
    """The e-stop begins (its frames not yet sent). ``fault`` None: the operator's, or an
    activation's own, which keeps ``last_error`` as it is."""
    state.stop_fault = fault
    state.estop_attempts = 0
    state.estop_delivered = 0
    state.estop_confirmed = False
    error = _estop_error(fault, state.send_failures)
    if error is not None:
        state.last_error = error


def estop_send_result(state: FaultState, *, delivered: bool) -> None:
    state.estop_attempts += 1
    if delivered:
        state.estop_delivered += 1


def confirm_estop(state: FaultState) -> None:
    """The arm's status reports the e-stop: no more e-stop frames."""
    state.estop_confirmed = True


def estop_done(state: FaultState) -> bool:
    """Confirmed by the arm, or sent (or tried, on a failing bus) ESTOP_RESENDS times."""
    return (
        state.estop_confirmed
        or state.estop_delivered >= ESTOP_RESENDS
        or state.estop_attempts >= ESTOP_RESENDS
    )


def clear_faults(state: FaultState, bus_off_frames: int) -> None:
    """The reset (activate, recover): nothing present, latched or pending. The counts and the
    log keep their history; bus-off frames seen so far no longer count."""
    state.faults = frozenset()
    state.latched.clear()
    state.estop_deadline = None
    state.estop_deadline_fault = None
    state.send_failures = 0
    state.last_send_failed = False
    state.bus_off_frames_seen = bus_off_frames
    state.stop_fault = None
    state.last_error = None


def _arm_faults(state: FaultState, seen: FaultInputs) -> frozenset[Fault]:
    """What the arm's status and its drivers report, decoded again only when a frame changed."""
    if seen.status is not None:
        state.status_faults = arm_status_faults(seen.status)
    if seen.drivers is not None:
        found: set[Fault] = set()
        for can_id, data in seen.drivers.items():
            found |= driver_faults(data, can_id)
        state.driver_faults = frozenset(found)
    return state.status_faults | state.driver_faults


def _escalation(
    state: FaultState, conditions: frozenset[Fault], now: float, safety: SafetySettings
) -> Fault | None:
    for fault in sorted(conditions, key=lambda f: f.value):
        if reaction_for(safety.fault_reactions, fault) is FaultReaction.ESTOP:
            return fault
    if state.estop_deadline is not None and now >= state.estop_deadline:
        return state.estop_deadline_fault
    return None


def _estop_error(fault: Fault | None, send_failures: int) -> BridgeError | None:
    if fault is Fault.BUS_OFF:
        return BusOffError(
            "CAN bus-off: the arm was e-stopped (sent once the bus is back). Restore the bus "
            "(restart-ms, wiring, termination), move the arm to rest, then recover()"
        )
    if fault is Fault.REPEATED_SEND_FAILURES:
        return CanSendError(
            f"{send_failures} CAN sends failed in a row: the arm was e-stopped. Check "
            "the adapter and the bus load, move the arm to rest, then recover()"
        )
    if fault is not None:
        return SafetyStopError(
            f"{fault.value}: the arm was e-stopped (damped). Find the cause, move the arm to "
            "rest, then recover()",
            fault,
        )
    return None
