"""Typed errors of the arm bridge. All are :class:`cueflow_rt._rust.CueflowError` subclasses.

The 200 Hz tick never raises for a fault: it reacts (hold or e-stop) and reports a status value
(:class:`cueflow_rt.arm.safety.Fault`). These errors are raised at the edges: by lifecycle
calls that cannot do what was asked, and by :meth:`ArmBridge.run` /
:meth:`ArmBridge.raise_for_fault` after the tick has already put the arm in a safe state.
Each message says what to do next.
"""

from __future__ import annotations

from cueflow_rt._rust import CueflowError

__all__ = [
    "BridgeError",
    "BusOffError",
    "CanSendError",
    "ConfigureError",
    "EnableTimeoutError",
    "FeedbackTimeoutError",
    "FirmwareLimitsMismatchError",
    "FirmwareMismatchError",
    "LifecycleError",
    "NotAtRestError",
    "SafetyStopError",
]


class BridgeError(CueflowError):
    """Base of the arm bridge's errors."""


class LifecycleError(BridgeError):
    """A lifecycle call in a state that does not allow it (e.g. activate while unconfigured)."""


class ConfigureError(BridgeError):
    """Configure found the arm unfit to move; the bridge stays unconfigured."""


class FeedbackTimeoutError(ConfigureError):
    """No (or no fresh) feedback from the arm: check power, wiring, bitrate and the channel."""


class FirmwareMismatchError(ConfigureError):
    """The arm's firmware (0x4AF) is outside the range the profile declares. The MIT layout and
    the joint-zero convention depend on it; a wrong one can cause dangerous motion."""


class FirmwareLimitsMismatchError(ConfigureError):
    """The firmware-side limits read back (0x473, 0x47C, 0x47B, 0x47E) differ from those
    written: the arm's own second safety layer is not what the profile says."""


class EnableTimeoutError(BridgeError):
    """The joints did not all report enabled (0x261-0x266 bit 6) in time."""


class NotAtRestError(BridgeError):
    """Disable and reset cut the motor power and drop the arm: refused away from the rest pose."""


class CanSendError(BridgeError):
    """Frames could not be sent. Transient ones are retried every tick while the arm holds;
    repeated ones e-stop the arm."""


class BusOffError(CanSendError):
    """The CAN controller is bus-off or the interface is down. The bridge e-stopped the arm (the
    e-stop frame is sent as soon as the bus is back). Recovery: restore the bus (the kernel's
    ``restart-ms`` restarts a bus-off controller; check wiring and termination), move the arm to
    rest, then call ``recover()``."""


class SafetyStopError(BridgeError):
    """The bridge e-stopped the arm for a fault (``fault`` says which). Recovery: find the
    cause, move the arm to rest, then call ``recover()``."""

    def __init__(self, message: str, fault: object = None) -> None:
        super().__init__(message)
        self.fault = fault
