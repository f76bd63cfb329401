"""Faults the bridge watches for, the reaction tier of each (from the profile), and what the
arm's own status frames say.

Tiers (``[safety.fault_reactions]`` in the profile; the PiPER defaults in brackets):

* ``hold``: decelerate within the smoothing limits and hold the pose, powered; resume when the
  condition clears [no fresh chunk, a rejected target, a transient send error].
* ``estop``: damped e-stop (0x150 = 0x01: the motors become dampers, the arm sinks slowly) [feedback
  silent past its timeout, repeated send failures, bus-off, an arm-reported collision or error].
* ``hold_then_estop``: hold at once, e-stop after ``hold_then_estop_s`` [an exception in user code,
  SIGINT, SIGTERM].

Leaving an e-stop is an operator's call and only from the rest pose: the reset that clears it
cuts the motor power and drops the arm.
"""

from __future__ import annotations

import enum

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError, Frame, decode_frame
from cueflow_rt.arm.fields import number, text
from cueflow_rt.config import ArmProfile, FaultReaction, FaultReactions

__all__ = ["Fault", "arm_status_faults", "at_rest", "driver_faults", "reaction_for"]


class Fault(enum.Enum):
    """A fault condition; the value is its key in ``[safety.fault_reactions]``."""

    NO_FRESH_CHUNK = "no_fresh_chunk"
    TARGET_REJECTED = "target_rejected"
    SEND_ERROR = "send_error"
    REPEATED_SEND_FAILURES = "repeated_send_failures"
    FEEDBACK_STALE = "feedback_stale"
    BUS_OFF = "bus_off"
    ARM_COLLISION = "arm_collision"
    ARM_ERROR = "arm_error"
    USER_EXCEPTION = "user_exception"
    SIGNAL = "signal"


def reaction_for(reactions: FaultReactions, fault: Fault) -> FaultReaction:
    reaction: FaultReaction = getattr(reactions, fault.value)
    return reaction


def arm_status_faults(data: bytes) -> frozenset[Fault]:
    """Faults in an 0x2A1 frame: the arm status byte and the error-code bits."""
    try:
        frame = decode_frame(0x2A1, data)
    except CueflowError:
        return frozenset({Fault.ARM_ERROR})  # an undecodable status is not a healthy arm
    assert isinstance(frame, Frame)
    status = text(frame, "arm_status")
    out: set[Fault] = set()
    if status == "collision":
        out.add(Fault.ARM_COLLISION)
    elif status == "target_over_limit":
        out.add(Fault.TARGET_REJECTED)  # the arm refused our target and keeps its previous one
    elif status != "normal":
        out.add(Fault.ARM_ERROR)  # e-stop pressed elsewhere, comm error, over-temperature, ...
    if int(number(frame, "err_code")) & 0x3F:  # bits 0-5: joint 1-6 communication errors
        out.add(Fault.ARM_ERROR)
    return frozenset(out)


def driver_faults(data: bytes, can_id: int) -> frozenset[Fault]:
    """Faults in a joint driver's 0x261-0x266 frame (bit flags of byte 5)."""
    try:
        frame = decode_frame(can_id, data)
    except CueflowError:
        return frozenset({Fault.ARM_ERROR})
    assert isinstance(frame, Frame)
    f = frame.fields
    out: set[Fault] = set()
    if f["collision_protection"] is True:
        out.add(Fault.ARM_COLLISION)
    if any(f[k] is True for k in ("driver_error", "over_current", "stall_protection")):
        out.add(Fault.ARM_ERROR)
    if f["motor_over_temp"] is True or f["driver_over_temp"] is True:
        out.add(Fault.ARM_ERROR)
    return frozenset(out)


def at_rest(q: npt.ArrayLike | None, profile: ArmProfile) -> bool:
    """Every joint within ``rest_tolerance`` of the rest pose (measured joints; None: unknown)."""
    if q is None:
        return False
    qa = np.asarray(q, dtype=np.float64)
    rest = np.asarray(profile.safety.rest_pose, dtype=np.float64)
    return bool(
        qa.shape == rest.shape and np.all(np.abs(qa - rest) <= profile.safety.rest_tolerance)
    )
