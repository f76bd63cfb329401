"""Typed errors of the bridge process. Each message says what went wrong and what to do."""

from __future__ import annotations

from cueflow_rt._rust import CueflowError
from cueflow_rt.runtime.action_check import ActionSpecMismatchError

__all__ = [
    "CameraError",
    "DeployError",
    "LinkLostError",
    "ReturnMotionError",
    "RunInterruptedError",
    "ServerRefusedError",
    "ServerSpecMismatchError",
    "SimCheckpointRefusedError",
    "StagingFailedError",
    "TaskRefusedError",
]


class DeployError(CueflowError, RuntimeError):
    """Base of the bridge process's errors."""


class ServerSpecMismatchError(ActionSpecMismatchError):
    """The server's actions or observations do not match this robot (joint order, units, zero
    convention, action rate, horizon, cameras); nothing was moved."""


class SimCheckpointRefusedError(ActionSpecMismatchError):
    """The server runs a checkpoint trained in simulation and this profile drives a real arm;
    rerun with ``--allow-sim-checkpoint`` to accept it knowingly."""


class CameraError(DeployError):
    """A camera could not be opened or delivered a frame of the wrong size."""


class LinkLostError(DeployError):
    """The policy server stayed unreachable (or stalled) through every reconnection attempt;
    the arm was brought to a stop and holds its pose, powered."""


class ServerRefusedError(DeployError):
    """The server answered an observation with an error (its text is included)."""


class TaskRefusedError(DeployError):
    """System 2 could not ground the instruction (not found, unparsed, ambiguous): nothing
    moved. Ask the user again."""


class RunInterruptedError(DeployError):
    """The run ended before the task did (a signal, or the run's own time cap); the arm was
    stopped by the arm bridge's fault tiers."""


class ReturnMotionError(DeployError):
    """The scripted return to the waiting pose would leave the joint limits or enter a keep-out
    box; the arm holds where it is. Move it back by hand (or jog it) and retry."""


class StagingFailedError(DeployError):
    """Mobile-base staging could not go on: the move to the holding pose failed a check, or the
    object was lost on the way. Inference was paused and the arm stopped where it was, powered;
    take it over by hand (the message says what happened)."""
