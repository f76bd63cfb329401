"""The PiPER emulator's steppable dynamics core: what the arm's body and firmware do over time.

No bus, no threads, no clock: ``step(dt)`` advances the state, so the simulator can run it faster
than real time and the emulator's bus thread can run it at the arm's rates. Commands arrive as
method calls (the bus side turns CAN frames into them).

What it models, and how roughly (an emulation for tests and the demo, not a system identification):

* Enabled joints in CAN control track their position target like the firmware's MOVE J loop: a
  first-order approach (time constant ``tracking_time_constant``) capped by the firmware's
  speed (0x474 max speed x the 0x151 speed percent) and acceleration (0x475), braking in time
  so it does not overshoot. Tracking ignores gravity (the servo holds against it).
* A target outside the firmware's angle limits is refused whole, the arm keeps its previous
  target and reports "target over limit" (status 4) with the joints' angle-limit flags, as the
  real arm does (piper_sdk#94).
* Disabled joints fall under gravity (point masses on the links, masses of the vendor's CAD
  export) against light viscous friction, until a mechanical stop: disabling drops the arm.
* Quick e-stop (0x150 = 1) keeps the motors on as heavy dampers only: a slow, damped descent.
  Reset (0x150 = 2) clears the e-stop and the errors and cuts the power: the arm drops. After a
  reset the arm needs two enable requests before it enables (piper_sdk#66).
* A collision (injected) stops tracking as an e-stop does and reports status 7.
* The gripper tracks its width target at a rate limit while enabled, stops on an object between
  the jaws (and then reads the commanded effort), and reads zero until its max stroke is
  configured (0x47D).
* The state carries what the feedback frames need: joints, speeds and motor torques, the flange
  pose from our kinematics, enable bits, status and limit flags, the gripper.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics, xyz_rpy_from_pose

__all__ = ["ArmStatus", "DynamicsParams", "DynamicsState", "PiperDynamics"]

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6
GRAVITY = 9.81


class ArmStatus(enum.IntEnum):
    """0x2A1 byte 1 values the emulator produces."""

    NORMAL = 0x00
    EMERGENCY_STOP = 0x01
    TARGET_OVER_LIMIT = 0x04
    COLLISION = 0x07


@dataclass(frozen=True)
class DynamicsParams:
    tracking_time_constant: float = 0.04  # s, position-loop lag of an enabled joint
    max_substep: float = 0.002  # s, longest internal integration step
    # Point masses (frame, offset in that frame m, kg): upper arm, forearm, wrist, gripper.
    # Masses: the vendor's CAD export (links 2, 3, 4+5, 6+gripper+fingers); positions: the
    # middle of each link on our frames. Enough for a gravity torque of the right size and sign.
    masses: tuple[tuple[str, tuple[float, float, float], float], ...] = (
        ("link2", (0.142515, 0.0, 0.0), 0.464),
        ("link3", (-0.01099, -0.125375, 0.0), 0.220),
        ("link4", (0.0, 0.0, 0.0), 0.266),
        ("link6", (0.0, 0.0, 0.054), 0.212),
    )
    # Reflected rotor inertia, kg m^2 (geared joints): keeps the wrist's inertia above zero.
    armature: tuple[float, ...] = (0.02, 0.02, 0.02, 0.005, 0.005, 0.005)
    friction: tuple[float, ...] = (0.3, 0.3, 0.3, 0.05, 0.05, 0.05)  # N m s/rad, disabled
    # Coulomb friction of an unpowered geared joint, N m: a limp joint whose gravity torque is
    # below it stays put (the folded arm's wrist does not flop when the power goes), one above
    # it falls (the shoulder of a raised arm).
    stiction: tuple[float, ...] = (0.5, 0.5, 0.5, 0.3, 0.3, 0.3)
    estop_damping: tuple[float, ...] = (40.0, 40.0, 40.0, 5.0, 5.0, 5.0)  # N m s/rad, e-stop
    gripper_speed: float = 0.1  # m/s
    reached_tolerance: float = 1e-3  # rad, for the "target reached" flag of 0x2A1
    enables_after_reset: int = 2  # enable requests needed after a reset


@dataclass(frozen=True)
class DynamicsState:
    time: float  # s since construction
    q: FloatArray  # (6,) rad
    qd: FloatArray  # (6,) rad/s
    effort: FloatArray  # (6,) N m, motor torque (0 when limp)
    flange_xyz: FloatArray  # (3,) m, the end pose the arm reports (0x2A2-0x2A4)
    flange_rpy: FloatArray  # (3,) rad, R = Rz Ry Rx
    joint_enabled: tuple[bool, ...]
    gripper_width: float  # m, true opening
    gripper_effort: float  # N m, grip torque (the commanded effort while squeezing an object)
    gripper_feedback: float  # m, what 0x2A8 reports (0 until the max stroke is configured)
    gripper_enabled: bool
    status: ArmStatus
    angle_limit_flags: tuple[bool, ...]  # 0x2A1 err_code bits 8-13
    target_reached: bool  # 0x2A1 byte 4 == 0
    can_control: bool


class PiperDynamics:
    """One emulated PiPER: joints, gripper, power and fault state."""

    def __init__(
        self,
        kinematics: PiperKinematics,
        params: DynamicsParams | None = None,
        q0: npt.ArrayLike | None = None,
        gripper_width: float = 0.0,
    ) -> None:
        profile = kinematics.profile
        self.kinematics = kinematics
        self.params = params or DynamicsParams()
        self._mass_points = [(frame, offset) for frame, offset, _ in self.params.masses]
        self._mass = np.array([m for _, _, m in self.params.masses])
        self._armature = np.asarray(self.params.armature, dtype=np.float64)
        self._friction = np.asarray(self.params.friction, dtype=np.float64)
        self._stiction = np.asarray(self.params.stiction, dtype=np.float64)
        self._estop_damping = np.asarray(self.params.estop_damping, dtype=np.float64)

        # Mechanical stops: the vendor limits (the arm cannot be driven past them).
        self._stop_lower = np.asarray(profile.limits.lower, dtype=np.float64)
        self._stop_upper = np.asarray(profile.limits.upper, dtype=np.float64)
        # Firmware-side settings, as after power-up: vendor angle limits, 3 rad/s, 5 rad/s^2.
        self.firmware_lower = self._stop_lower.copy()
        self.firmware_upper = self._stop_upper.copy()
        self.firmware_max_speed = np.full(N_JOINTS, 3.0)
        self.firmware_max_acceleration = np.full(N_JOINTS, 5.0)
        self.speed_percent = 0
        self.can_control = False
        self._gripper_max = profile.gripper.width_max

        rest = np.asarray(profile.safety.rest_pose if q0 is None else q0, dtype=np.float64)
        self.time = 0.0
        self.q = np.clip(rest, self._stop_lower, self._stop_upper)
        self.qd = np.zeros(N_JOINTS)
        self.effort = np.zeros(N_JOINTS)  # N m, motor torque of the last substep
        self.target = self.q.copy()
        self.joint_enabled = np.zeros(N_JOINTS, dtype=bool)
        self.status = ArmStatus.NORMAL
        self.angle_limit_flags = np.zeros(N_JOINTS, dtype=bool)
        self.gripper_width = float(np.clip(gripper_width, 0.0, self._gripper_max))
        self.gripper_target = self.gripper_width
        self.gripper_effort = 0.0
        self.gripper_effort_feedback = 0.0
        self.gripper_enabled = False
        self.gripper_stroke_configured_mm = 0
        self.object_width: float | None = None  # an object between the jaws (sim and tests)
        self._enables_pending = 0  # after a reset: enable requests still to be ignored

    # --- commands (what CAN frames turn into) -------------------------------------------------

    def set_motion_mode(self, can_control: bool, speed_percent: int) -> None:
        """0x151: CAN command mode and the speed percent of MOVE J."""
        self.can_control = can_control
        self.speed_percent = int(np.clip(speed_percent, 0, 100))

    def enable(self, joints: Iterable[int] | None = None) -> None:
        """0x471 enable (joint indices 0-5; None = all). Holds each joint where it is."""
        if self._enables_pending > 0:
            self._enables_pending -= 1
            return
        for j in range(N_JOINTS) if joints is None else joints:
            if not self.joint_enabled[j]:
                self.joint_enabled[j] = True
                self.target[j] = self.q[j]
                self.qd[j] = 0.0

    def disable(self, joints: Iterable[int] | None = None) -> None:
        """0x471 disable: the joints go limp (and fall)."""
        for j in range(N_JOINTS) if joints is None else joints:
            self.joint_enabled[j] = False

    def emergency_stop(self) -> None:
        """0x150 = 1: damped descent."""
        self.status = ArmStatus.EMERGENCY_STOP

    def reset(self) -> None:
        """0x150 = 2: clear e-stop and errors; the power goes and the arm drops."""
        self.status = ArmStatus.NORMAL
        self.angle_limit_flags[:] = False
        self.joint_enabled[:] = False
        self.gripper_enabled = False
        self.can_control = False
        self._enables_pending = max(self.params.enables_after_reset - 1, 0)

    def inject_collision(self) -> None:
        """The arm's collision detection fired (test hook)."""
        self.status = ArmStatus.COLLISION

    def set_joint_target(self, q: npt.ArrayLike) -> bool:
        """0x155-0x157 in MOVE J. Ignored outside CAN control or while stopped; refused whole
        (status 4) when any joint is outside the firmware's angle limits."""
        target = np.asarray(q, dtype=np.float64).reshape(-1)
        if not self.can_control or self.status in (ArmStatus.EMERGENCY_STOP, ArmStatus.COLLISION):
            return False
        if target.shape != (N_JOINTS,):
            raise ValueError(f"joint target needs {N_JOINTS} values, got {target.shape}")
        over = ~((target >= self.firmware_lower) & (target <= self.firmware_upper))  # NaN: over
        if np.any(over):
            self.status = ArmStatus.TARGET_OVER_LIMIT
            self.angle_limit_flags = over
            return False
        if self.status is ArmStatus.TARGET_OVER_LIMIT:
            self.status = ArmStatus.NORMAL
            self.angle_limit_flags[:] = False
        self.target = target.copy()
        return True

    def set_gripper(self, width: float, effort: float, enabled: bool) -> None:
        """0x159: width target (m), effort (N m), enable flag."""
        self.gripper_enabled = enabled
        if enabled and np.isfinite(width):
            self.gripper_target = float(np.clip(width, 0.0, self._gripper_max))
            self.gripper_effort = float(effort)

    def configure_gripper_stroke(self, max_stroke_mm: int) -> None:
        """0x47D: until this is written the gripper reads zero (as on the real arm)."""
        self.gripper_stroke_configured_mm = int(max_stroke_mm)

    def set_firmware_limits(
        self,
        joint: int,
        lower: float | None = None,
        upper: float | None = None,
        max_speed: float | None = None,
        max_acceleration: float | None = None,
    ) -> None:
        """0x474/0x475 for one joint; None leaves a value unchanged (the frames' 0x7FFF)."""
        if lower is not None:
            self.firmware_lower[joint] = lower
        if upper is not None:
            self.firmware_upper[joint] = upper
        if max_speed is not None:
            self.firmware_max_speed[joint] = max_speed
        if max_acceleration is not None:
            self.firmware_max_acceleration[joint] = max_acceleration

    # --- dynamics -----------------------------------------------------------------------------

    def gravity_and_inertia(self, q: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Generalized gravity torque (6,) N m and the diagonal of the inertia matrix (6,)."""
        _, jac = self.kinematics.point_jacobians(q, self._mass_points)
        # tau = sum m J^T (0, 0, -g);  M_jj = sum m |J[:, j]|^2 + armature.
        torque = -GRAVITY * np.einsum("n,nj->j", self._mass, jac[:, 2, :])
        inertia = np.einsum("n,nkj->j", self._mass, jac**2) + self._armature
        return torque, inertia

    def potential_energy(self, q: npt.ArrayLike) -> float:
        positions, _ = self.kinematics.point_jacobians(q, self._mass_points)
        return float(GRAVITY * self._mass @ positions[:, 2])

    def step(self, dt: float) -> DynamicsState:
        """Advance ``dt`` seconds (in substeps of at most ``max_substep``)."""
        if not dt > 0:
            raise ValueError(f"step needs dt > 0, got {dt}")
        n = max(1, int(np.ceil(dt / self.params.max_substep - 1e-9)))
        h = dt / n
        for _ in range(n):
            self._substep(h)
        self.time += dt
        return self.state()

    def _substep(self, h: float) -> None:
        torque, inertia = self.gravity_and_inertia(self.q)
        stopped = self.status in (ArmStatus.EMERGENCY_STOP, ArmStatus.COLLISION)
        tracking = self.joint_enabled & (not stopped)
        damped = self.joint_enabled & stopped
        limp = ~self.joint_enabled

        qd = self.qd.copy()
        # Firmware position loop: approach the target at most at the speed cap, and never faster
        # than the acceleration cap can brake from before the target (no overshoot).
        v_cap = self.firmware_max_speed * (self.speed_percent / 100.0)
        a_cap = self.firmware_max_acceleration
        error = self.target - self.q
        speed = np.minimum.reduce(
            [
                v_cap,
                np.sqrt(2.0 * a_cap * np.abs(error)),
                np.abs(error) / self.params.tracking_time_constant,
            ]
        )
        dv = np.clip(np.sign(error) * speed - qd, -a_cap * h, a_cap * h)
        qd[tracking] = (qd + dv)[tracking]
        # Gravity against damping, implicit in the damping so a stiff damper stays stable.
        for mask, damping in ((damped, self._estop_damping), (limp, self._friction)):
            qd[mask] = ((qd + h * torque / inertia) / (1.0 + h * damping / inertia))[mask]
        # Coulomb friction on limp joints: it takes up to stiction/inertia*h of speed per substep
        # and never reverses the motion.
        grip = self._stiction * h / inertia
        qd[limp] = (np.sign(qd) * np.maximum(np.abs(qd) - grip, 0.0))[limp]
        # Motor torque, as the driver feedback (0x251-0x256) would report it: the servo carries
        # gravity and the acceleration it commands; the e-stop damper only resists motion.
        effort = np.zeros(N_JOINTS)
        effort[tracking] = (inertia * (qd - self.qd) / h - torque)[tracking]
        effort[damped] = (-self._estop_damping * qd)[damped]
        self.effort = effort
        q = self.q + h * qd
        # Mechanical stops: inelastic.
        hit = (q < self._stop_lower) | (q > self._stop_upper)
        q = np.clip(q, self._stop_lower, self._stop_upper)
        qd[hit] = 0.0
        self.q, self.qd = q, qd

        self.gripper_effort_feedback = 0.0
        if self.gripper_enabled and not stopped:
            goal = self.gripper_target
            if self.object_width is not None and goal < self.object_width <= self.gripper_width:
                goal = self.object_width  # the jaws close on the object and stop there
                if self.gripper_width <= self.object_width + 1e-9:
                    self.gripper_effort_feedback = self.gripper_effort  # squeezing it
            step = np.clip(goal - self.gripper_width, -self.params.gripper_speed * h,
                           self.params.gripper_speed * h)  # fmt: skip
            self.gripper_width = float(self.gripper_width + step)

    def state(self) -> DynamicsState:
        reached = bool(
            np.all(np.abs(self.target - self.q) < self.params.reached_tolerance)
            and np.all(np.abs(self.qd) < 10 * self.params.reached_tolerance)
        )
        feedback = self.gripper_width if self.gripper_stroke_configured_mm > 0 else 0.0
        xyz, rpy = xyz_rpy_from_pose(self.kinematics.flange_pose(self.q))
        return DynamicsState(
            time=self.time,
            q=self.q.copy(),
            qd=self.qd.copy(),
            effort=self.effort.copy(),
            flange_xyz=xyz,
            flange_rpy=rpy,
            joint_enabled=tuple(bool(e) for e in self.joint_enabled),
            gripper_width=self.gripper_width,
            gripper_effort=self.gripper_effort_feedback,
            gripper_feedback=feedback,
            gripper_enabled=self.gripper_enabled,
            status=self.status,
            angle_limit_flags=tuple(bool(f) for f in self.angle_limit_flags),
            target_reached=reached,
            can_control=self.can_control,
        )
