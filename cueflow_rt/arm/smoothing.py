"""Jerk-limited online smoothing with Ruckig: one ``update(target)`` per command tick.

Seven degrees of freedom: the six joints (rad) and the gripper opening (m), each with the
profile's velocity, acceleration and jerk limits, and position limits (the joint limits less their
margin, the gripper range). Every tick Ruckig continues, or re-plans from the state it last
emitted, toward the latest target; a target that jumps (a new chunk) therefore bends the motion
without a discontinuity in position, velocity or acceleration.

Never intermediate waypoints: the community build of Ruckig sends them to a cloud API. This
module only ever gives Ruckig one target and builds it with zero waypoints.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import ruckig

from cueflow_rt.config import ArmProfile

__all__ = ["N_DOF", "SmoothedCommand", "Smoother", "SmootherStatus"]

N_DOF = 7  # joint1..joint6, gripper opening
FloatArray = npt.NDArray[np.float64]


class SmootherStatus(enum.Enum):
    MOVING = "moving"  # on the way to the target
    REACHED = "reached"  # at the target, at rest
    STOPPING = "stopping"  # braking to a halt (stop() was called), target ignored
    STOPPED = "stopped"  # halted after stop(), holding the position
    TARGET_REJECTED = "target_rejected"  # the target was not 7 finite numbers: previous kept
    FALLBACK_BRAKE = "fallback_brake"  # Ruckig could not plan within limits: braking instead


@dataclass(frozen=True)
class SmoothedCommand:
    """What the smoother emits for one tick: the state at the end of the tick."""

    position: FloatArray  # (7,) rad x6, m
    velocity: FloatArray
    acceleration: FloatArray
    status: SmootherStatus
    target: FloatArray  # (7,) the target in force after this tick (clamped into the limits)
    target_clamped: bool  # this tick's target was moved into the position limits


class Smoother:
    """Online trajectory generation at the profile's command rate."""

    def __init__(self, profile: ArmProfile, initial_position: npt.ArrayLike) -> None:
        limits, gripper = profile.limits, profile.gripper
        self.dt = profile.rates.command_dt
        self.max_velocity = np.array([*limits.velocity, gripper.velocity], dtype=np.float64)
        self.max_acceleration = np.array(
            [*limits.acceleration, gripper.acceleration], dtype=np.float64
        )
        self.max_jerk = np.array([*limits.jerk, gripper.jerk], dtype=np.float64)
        self.min_position = np.array([*limits.safe_lower, gripper.width_min], dtype=np.float64)
        self.max_position = np.array([*limits.safe_upper, gripper.width_max], dtype=np.float64)

        # Two positional arguments: no waypoint capacity at all (see the module docstring).
        self._otg = ruckig.Ruckig(N_DOF, self.dt)
        self._input = ruckig.InputParameter(N_DOF)
        self._output = ruckig.OutputParameter(N_DOF)
        inp = self._input
        inp.max_velocity = self.max_velocity.tolist()
        inp.max_acceleration = self.max_acceleration.tolist()
        inp.max_jerk = self.max_jerk.tolist()
        inp.target_acceleration = [0.0] * N_DOF  # never changed: we stop at targets
        self._target = np.zeros(N_DOF)
        self._stopping = False
        # What was last written into Ruckig's input (see _plan_position).
        self._braking = True
        self._min_list = self.min_position.tolist()
        self._max_list = self.max_position.tolist()
        self._applied_lower: list[float] | None = None
        self._applied_upper: list[float] | None = None
        self._applied_target: list[float] | None = None
        self._applied_velocity: list[float] | None = None
        self.reset(initial_position)

    # --- state ----------------------------------------------------------------------------

    def reset(self, position: npt.ArrayLike) -> None:
        """Start at rest at ``position`` (the measured pose at activation: no jump), holding it."""
        p = np.asarray(position, dtype=np.float64).reshape(-1)
        if p.shape != (N_DOF,) or not np.all(np.isfinite(p)):
            raise ValueError(f"smoother reset needs {N_DOF} finite numbers, got {p!r}")
        # A measured pose may sit inside the margin (the folded rest pose does); start there and
        # let the first target lead it inward, rather than jumping the state.
        self._set_state(p, np.zeros(N_DOF), np.zeros(N_DOF))
        self._target = np.clip(p, self.min_position, self.max_position)
        self._stopping = False
        self._plan_position(self._target, np.zeros(N_DOF))

    @property
    def position(self) -> FloatArray:
        return np.array(self._input.current_position)

    @property
    def velocity(self) -> FloatArray:
        return np.array(self._input.current_velocity)

    @property
    def acceleration(self) -> FloatArray:
        return np.array(self._input.current_acceleration)

    @property
    def target(self) -> FloatArray:
        return self._target.copy()

    def _set_state(self, p: FloatArray, v: FloatArray, a: FloatArray) -> None:
        inp = self._input
        inp.current_position = p.tolist()
        inp.current_velocity = v.tolist()
        inp.current_acceleration = a.tolist()

    def _plan_position(self, target: FloatArray, target_velocity: FloatArray) -> None:
        inp = self._input
        if self._braking:
            inp.control_interface = ruckig.ControlInterface.Position
            inp.synchronization = ruckig.Synchronization.Time  # all DoFs arrive together
            self._braking = False
        # A state outside the position limits (a measured pose inside the margin) would make
        # every plan infeasible; widen the limit to where the state is, so it can only move in.
        # Plain lists here: this runs every tick and numpy's per-call overhead dominates 7 floats.
        current = inp.current_position
        lower = [min(a, b) for a, b in zip(self._min_list, current, strict=True)]
        upper = [max(a, b) for a, b in zip(self._max_list, current, strict=True)]
        if lower != self._applied_lower:
            inp.min_position = self._applied_lower = lower
        if upper != self._applied_upper:
            inp.max_position = self._applied_upper = upper
        # Only touch Ruckig's input when the plan changes: an unchanged input lets it continue
        # its trajectory instead of re-planning.
        target_list, velocity_list = target.tolist(), target_velocity.tolist()
        if target_list != self._applied_target:
            inp.target_position = self._applied_target = target_list
        if velocity_list != self._applied_velocity:
            inp.target_velocity = self._applied_velocity = velocity_list

    def _plan_brake(self) -> None:
        """Velocity interface toward zero velocity: the jerk-limited quickest halt."""
        inp = self._input
        inp.control_interface = ruckig.ControlInterface.Velocity
        # Each DoF halts as fast as it can: synchronising would stretch, and so lengthen, the
        # stopping distance of the quicker ones.
        inp.synchronization = ruckig.Synchronization.No
        inp.target_velocity = [0.0] * N_DOF
        self._braking = True
        self._applied_velocity = [0.0] * N_DOF

    # --- the tick ---------------------------------------------------------------------------

    def update(
        self, target: npt.ArrayLike, target_velocity: npt.ArrayLike | None = None
    ) -> SmoothedCommand:
        """Advance one tick toward ``target`` (7 values) and return the command for this tick.

        ``target_velocity`` (optional, 7 values) lets a streamed target be followed without
        stopping at every sample; it is clipped to the velocity limits, and ignored while
        stopping or when the target did not change since the last tick.
        """
        if self._stopping:
            return self._step(SmootherStatus.STOPPING, False)
        t = np.asarray(target, dtype=np.float64).reshape(-1)
        if t.shape != (N_DOF,) or not np.all(np.isfinite(t)):
            return self._step(SmootherStatus.TARGET_REJECTED, False)
        clipped = np.clip(t, self.min_position, self.max_position)
        tv = np.zeros(N_DOF)
        # A velocity only goes with a target that moved: Ruckig arrives with it and then keeps
        # drifting at it, so an unchanged target must be one to stop at.
        if target_velocity is not None and not np.array_equal(clipped, self._target):
            tv = np.asarray(target_velocity, dtype=np.float64).reshape(-1)
            if tv.shape != (N_DOF,) or not np.all(np.isfinite(tv)):
                return self._step(SmootherStatus.TARGET_REJECTED, False)
            tv = np.clip(tv, -self.max_velocity, self.max_velocity)
            # No velocity at a target on a position limit: it would carry the arm past it.
            tv[(clipped <= self.min_position) | (clipped >= self.max_position)] = 0.0
        self._target = clipped
        self._plan_position(clipped, tv)
        return self._step(SmootherStatus.MOVING, bool(np.any(clipped != t)))

    def stop(self) -> None:
        """Brake to a halt within the limits and hold there (no fresh chunk, a fault)."""
        self._stopping = True
        self._plan_brake()

    def resume(self) -> None:
        """Leave a stop: hold the current position until the next ``update``."""
        self._stopping = False
        self._target = np.clip(self.position, self.min_position, self.max_position)
        self._plan_position(self._target, np.zeros(N_DOF))

    def _step(self, status: SmootherStatus, clamped: bool) -> SmoothedCommand:
        inp, out = self._input, self._output
        try:
            result = self._otg.update(inp, out)
        except ruckig.RuckigError:
            result = ruckig.Result.Error
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            # No plan to the target within the limits from this state (e.g. moving fast toward a
            # position limit): brake this tick, which is always feasible, and aim again next tick.
            self._plan_brake()
            result = self._otg.update(inp, out)
            status = SmootherStatus.STOPPING if self._stopping else SmootherStatus.FALLBACK_BRAKE
            if not self._stopping:
                self._plan_position(self._target, np.zeros(N_DOF))
        elif result == ruckig.Result.Finished:
            if status is SmootherStatus.MOVING:
                status = SmootherStatus.REACHED
            elif status is SmootherStatus.STOPPING:
                status = SmootherStatus.STOPPED
        out.pass_to_input(inp)
        return SmoothedCommand(
            position=np.array(out.new_position),
            velocity=np.array(out.new_velocity),
            acceleration=np.array(out.new_acceleration),
            status=status,
            target=self._target.copy(),
            target_clamped=clamped,
        )
