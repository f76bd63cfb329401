"""PiPER kinematics with Pinocchio: FK, frame Jacobians, damped-least-squares IK, limit and
keep-out checks, and the turn of a policy action into a joint target.

Frames come from the profile's URDF (ours, written from the firmware's DH table, so ``link6`` is
the flange pose the arm reports). The gripper jaws are locked out of the model: the kinematic
chain is the six arm joints, and the gripper opening is carried alongside as a seventh value.
Poses are 4x4 homogeneous matrices in metres in the arm's base frame; Euler angles are
roll-pitch-yaw with R = Rz(yaw) Ry(pitch) Rx(roll), the convention of the arm's end-pose frames.

Nothing here raises in the hot path for a bad target: IK returns an :class:`IkResult` and action
conversion a :class:`JointTarget`, each saying whether it may be sent and why not.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from cueflow_rt.arm.limits import ArmLimits, KeepOutHit
from cueflow_rt.config import ArmProfile, load_arm_profile

__all__ = ["IkResult", "JointTarget", "PiperKinematics", "pose_from_xyz_rpy", "xyz_rpy_from_pose"]

FloatArray = npt.NDArray[np.float64]
PoseFrame = Literal["flange", "tcp"]

TCP_FRAME = "tcp"
# The chain checked against keep-out boxes starts at the shoulder: base_link and link1 sit inside
# the arm's own base housing and cannot leave it.
_CHECKED_LINKS = ("link2", "link3", "link4", "link5", "link6")
_MAX_STEP = 0.5  # rad, longest IK step in joint space
# Seeds the hot path tries (warm start, then joint1 pointed at the target, then the rest pose):
# a pose action far from every one of them is refused rather than searched for at 200 Hz.
HOT_PATH_SEEDS = 3
_RENDER_LINKS = ("base_link", "link1", "link2", "link3", "link4", "link5", "link6")


def pose_from_xyz_rpy(xyz: npt.ArrayLike, rpy: npt.ArrayLike) -> FloatArray:
    """4x4 pose from a position (m) and roll-pitch-yaw (rad), R = Rz Ry Rx."""
    pose = np.eye(4)
    r, p, y = np.asarray(rpy, dtype=np.float64)
    pose[:3, :3] = pin.rpy.rpyToMatrix(float(r), float(p), float(y))
    pose[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return pose


def xyz_rpy_from_pose(pose: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Position (m) and roll-pitch-yaw (rad) of a 4x4 pose."""
    t = np.asarray(pose, dtype=np.float64)
    rpy = np.asarray(pin.rpy.matrixToRpy(np.ascontiguousarray(t[:3, :3])), dtype=np.float64)
    return t[:3, 3].copy(), rpy


@dataclass(frozen=True)
class IkResult:
    q: FloatArray  # the best joint vector found (inside the safe limits), rad
    converged: bool
    iterations: int  # over all seeds tried
    position_error: float  # m, of the returned q
    rotation_error: float  # rad, of the returned q
    seed: int  # which seed gave q: 0 = the warm start


@dataclass(frozen=True)
class JointTarget:
    """A target for the smoother: six joints and the gripper opening, or why it was refused."""

    q: FloatArray  # rad; when refused, the joints the caller should keep (the current ones)
    gripper: float  # m
    accepted: bool
    clamped: bool  # a joint or the gripper was moved into its limits
    reason: str  # empty when accepted
    ik: IkResult | None = None
    keep_out: tuple[KeepOutHit, ...] = ()


class PiperKinematics:
    """Kinematics of one arm profile (by default its firmware's zero convention).

    Holds one Pinocchio ``Data`` as scratch space: use one instance per thread.
    """

    def __init__(
        self, profile: ArmProfile, zero_convention: Literal["new", "old"] | None = None
    ) -> None:
        self.profile = profile
        self.zero_convention = zero_convention or profile.firmware.zero_convention
        spec = profile.kinematics
        urdf = spec.urdf_for(self.zero_convention).read_text()
        full = pin.buildModelFromXML(urdf)

        arm_joints = spec.joint_names
        for name in arm_joints:
            if not full.existJointName(name):
                raise ValueError(f"{profile.source}: URDF has no joint {name!r}")
        lock = [
            full.getJointId(full.names[i])
            for i in range(1, full.njoints)
            if full.names[i] not in arm_joints
        ]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        if model.nq != len(arm_joints) or tuple(model.names[1:]) != arm_joints:
            raise ValueError(
                f"{profile.source}: expected the revolute chain {arm_joints}, "
                f"got {tuple(model.names[1:])} (nq={model.nq})"
            )

        for frame in (spec.base_frame, spec.flange_frame, *_CHECKED_LINKS):
            if not model.existFrame(frame):  # getFrameId would return nframes, not raise
                raise ValueError(f"{profile.source}: URDF has no frame {frame!r}")
        flange = model.frames[model.getFrameId(spec.flange_frame)]
        tcp_offset = pin.SE3(pin.rpy.rpyToMatrix(*spec.tcp_rpy), np.asarray(spec.tcp_xyz))
        model.addFrame(
            pin.Frame(
                TCP_FRAME,
                flange.parentJoint,
                model.getFrameId(spec.flange_frame),
                flange.placement * tcp_offset,
                pin.FrameType.OP_FRAME,
            )
        )
        extra_points = []
        for point in profile.safety.checked_points:
            if not model.existFrame(point.frame):
                raise ValueError(f"{profile.source}: checked point {point.name!r} on unknown frame")
            extra_points.append((point.name, model.getFrameId(point.frame), np.asarray(point.xyz)))

        # The URDF must not be narrower than the profile: the profile is the authority on limits.
        urdf_lower, urdf_upper = model.lowerPositionLimit, model.upperPositionLimit
        if np.any(np.asarray(profile.limits.lower) < urdf_lower - 1e-9) or np.any(
            np.asarray(profile.limits.upper) > urdf_upper + 1e-9
        ):
            raise ValueError(f"{profile.source}: joint limits lie outside the URDF's limits")

        self.model = model
        self.data = model.createData()
        self.limits = ArmLimits(profile)
        self.joint_names = arm_joints
        self._flange_id = model.getFrameId(spec.flange_frame)
        self._tcp_id = model.getFrameId(TCP_FRAME)
        self._render_ids = [model.getFrameId(n) for n in _RENDER_LINKS if model.existFrame(n)]
        self.render_names: tuple[str, ...] = (
            *(n for n in _RENDER_LINKS if model.existFrame(n)),
            TCP_FRAME,
        )
        self._checked_ids = [model.getFrameId(n) for n in (*_CHECKED_LINKS, TCP_FRAME)]
        self._extra_points = extra_points
        self._segment_samples = profile.safety.segment_samples
        samples = self._segment_samples
        self._fractions = np.arange(samples + 1, dtype=np.float64) / (samples + 1)
        self.checked_names = self._make_checked_names()
        self._rest = np.asarray(profile.safety.rest_pose, dtype=np.float64)
        self._seeds = self._make_seeds()
        # The wrist centre (joints 4-6 intersect at link4's origin) seen from joint6, for seeding.
        self._fk(self._rest)
        joint6 = self.model.frames[self._flange_id].parentJoint
        wrist = self.data.oMf[self.model.getFrameId("link4")].translation
        self._wrist_in_joint6 = np.asarray(self.data.oMi[joint6].actInv(wrist))

    @classmethod
    def from_profile(
        cls, name_or_path: str, zero_convention: Literal["new", "old"] | None = None
    ) -> PiperKinematics:
        return cls(load_arm_profile(name_or_path), zero_convention)

    # --- forward kinematics -----------------------------------------------------------------

    def _fk(self, q: npt.ArrayLike) -> None:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))

    def frame_pose(self, q: npt.ArrayLike, frame: str) -> FloatArray:
        if not self.model.existFrame(frame):
            raise ValueError(f"unknown frame {frame!r}")
        self._fk(q)
        return np.array(self.data.oMf[self.model.getFrameId(frame)].homogeneous)

    def flange_pose(self, q: npt.ArrayLike) -> FloatArray:
        """Pose of link6 (the flange, as the arm's end-pose feedback reports it)."""
        self._fk(q)
        return np.array(self.data.oMf[self._flange_id].homogeneous)

    def tcp_pose(self, q: npt.ArrayLike) -> FloatArray:
        """Pose of the gripper centre (the profile's TCP offset from the flange)."""
        self._fk(q)
        return np.array(self.data.oMf[self._tcp_id].homogeneous)

    def link_origins(self, q: npt.ArrayLike) -> FloatArray:
        """(n, 3) origins of base_link, link1..link6 and the TCP (names in ``render_names``)."""
        self._fk(q)
        ids = (*self._render_ids, self._tcp_id)
        return np.array([self.data.oMf[i].translation for i in ids])

    def jacobian(self, q: npt.ArrayLike, frame: PoseFrame = "tcp") -> FloatArray:
        """(6, 6) Jacobian of the frame's [linear; angular] velocity, in base-frame axes at the
        frame's origin (Pinocchio's LOCAL_WORLD_ALIGNED)."""
        fid = self._tcp_id if frame == "tcp" else self._flange_id
        q = np.asarray(q, dtype=np.float64)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return np.array(
            pin.getFrameJacobian(self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        )

    def point_jacobians(
        self, q: npt.ArrayLike, points: Sequence[tuple[str, npt.ArrayLike]]
    ) -> tuple[FloatArray, FloatArray]:
        """Positions (n, 3) and linear Jacobians (n, 3, 6) in base-frame axes of points fixed to
        frames, each given as (frame name, offset in that frame, m). One kinematics pass."""
        q = np.asarray(q, dtype=np.float64)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        positions = np.empty((len(points), 3))
        jacobians = np.empty((len(points), 3, 6))
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        for i, (frame, offset) in enumerate(points):
            fid = self.model.getFrameId(frame)
            if fid >= self.model.nframes:
                raise ValueError(f"unknown frame {frame!r}")
            placement = self.data.oMf[fid]
            lever = placement.rotation @ np.asarray(offset, dtype=np.float64)
            jac = pin.getFrameJacobian(self.model, self.data, fid, world)
            positions[i] = placement.translation + lever
            # v_point = v_frame + w x lever  ->  J_point = J_v - [lever]x J_w
            jacobians[i] = jac[:3] - pin.skew(lever) @ jac[3:]
        return positions, jacobians

    # --- keep-out ---------------------------------------------------------------------------

    def _make_checked_names(self) -> tuple[str, ...]:
        names: list[str] = []
        chain = (*_CHECKED_LINKS, TCP_FRAME)
        for a, b in itertools.pairwise(chain):
            names.append(a)
            names.extend(f"{a}-{b}@{k}" for k in range(1, self._segment_samples + 1))
        names.append(chain[-1])
        names.extend(name for name, _, _ in self._extra_points)
        return tuple(names)

    def checked_points(self, q: npt.ArrayLike) -> FloatArray:
        """(m, 3) points of the arm that keep-out checks use (names in ``checked_names``):
        the link chain from the shoulder to the TCP with samples along each segment, then the
        profile's extra points (the wrist camera...)."""
        self._fk(q)
        origins = np.array([self.data.oMf[i].translation for i in self._checked_ids])
        start, end = origins[:-1], origins[1:]
        # (segments, 1 + samples, 3): each segment's start, then its samples, in name order.
        chain = start[:, None, :] + self._fractions[None, :, None] * (end - start)[:, None, :]
        rows = [chain.reshape(-1, 3), origins[-1:]]
        rows.extend(
            np.asarray(self.data.oMf[fid].act(xyz))[None, :] for _, fid, xyz in self._extra_points
        )
        return np.concatenate(rows, axis=0)

    def keep_out_hits(self, q: npt.ArrayLike) -> list[KeepOutHit]:
        return self.limits.keep_out_hits(self.checked_points(q), self.checked_names)

    # --- inverse kinematics -----------------------------------------------------------------

    def _make_seeds(self) -> list[FloatArray]:
        """Fixed seeds tried after the warm start: the rest pose, the middle of the safe range,
        then deterministic spreads (the same every run, so IK is reproducible). The PiPER's
        narrow wrist ranges (J4 +-100 deg, J6 +-120 deg) leave projected DLS in local minima from a
        single seed; twenty spreads plus the base-angle variants below converged on 200 of 200
        random reachable poses (tests/test_kinematics.py measures it)."""
        lo, hi = self.limits.safe_lower, self.limits.safe_upper
        rng = np.random.default_rng(20261214)
        spread = [lo + rng.uniform(0.15, 0.85, size=lo.shape) * (hi - lo) for _ in range(20)]
        return [self._rest.copy(), 0.5 * (lo + hi), *spread]

    def _seeds_for(self, goal: pin.SE3, frame_id: int) -> list[FloatArray]:
        """Each fixed seed twice: as is, and with joint1 pointing at the wrist centre (joints 4-6
        intersect there, so joint1 is fixed by it up to the elbow branch)."""
        joint6_pose = goal * self.model.frames[frame_id].placement.inverse()
        centre = joint6_pose.act(self._wrist_in_joint6)
        joint1 = float(np.arctan2(centre[1], centre[0]))
        seeds: list[FloatArray] = []
        for seed in self._seeds:
            turned = seed.copy()
            turned[0] = joint1
            seeds.extend((turned, seed))
        return seeds

    def ik(
        self,
        target: npt.ArrayLike,
        q_seed: npt.ArrayLike | None = None,
        *,
        frame: PoseFrame = "tcp",
        max_seeds: int | None = None,
        max_iterations: int = 50,
        position_tolerance: float = 1e-5,
        rotation_tolerance: float = 1e-4,
        damping: float = 1.0,
    ) -> IkResult:
        """Damped least squares on the SE(3) log error, joints projected into the safe limits.

        Starts from ``q_seed`` (the warm start: the current joints), then tries the fixed seeds
        until one converges; returns the best attempt either way (``converged`` says which).
        ``seed`` in the result is 0 for the warm start when one was given. The damping is
        ``damping * |error|^2`` (Levenberg-Marquardt style): strong far from the goal and near
        singularities, vanishing at the goal so the last steps converge quadratically.
        """
        pose = np.asarray(target, dtype=np.float64)
        warm = None if q_seed is None else np.asarray(q_seed, dtype=np.float64).reshape(-1)
        warm_ok = warm is not None and warm.shape == (6,) and bool(np.all(np.isfinite(warm)))
        fallback = self.limits.clamp(warm) if warm is not None and warm_ok else self._rest.copy()
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            return IkResult(fallback, False, 0, float("inf"), float("inf"), 0)
        fid = self._tcp_id if frame == "tcp" else self._flange_id
        goal = pin.SE3(np.ascontiguousarray(pose[:3, :3]), pose[:3, 3].copy())
        seeds = ([fallback] if warm_ok else []) + self._seeds_for(goal, fid)
        if max_seeds is not None:
            seeds = seeds[:max_seeds]

        best: IkResult | None = None
        total = 0
        for index, seed in enumerate(seeds):
            q, iterations, pos_err, rot_err, ok = self._solve(
                goal, self.limits.clamp(seed), fid, max_iterations,
                position_tolerance, rotation_tolerance, damping,
            )  # fmt: skip
            total += iterations
            if best is None or pos_err + rot_err < best.position_error + best.rotation_error:
                best = IkResult(q, ok, total, pos_err, rot_err, index)
            if ok:
                return IkResult(q, True, total, pos_err, rot_err, index)
        if best is None:
            return IkResult(fallback, False, 0, float("inf"), float("inf"), 0)
        return IkResult(best.q, False, total, best.position_error, best.rotation_error, best.seed)

    def _solve(
        self,
        goal: pin.SE3,
        q: FloatArray,
        fid: int,
        max_iterations: int,
        position_tolerance: float,
        rotation_tolerance: float,
        damping: float,
    ) -> tuple[FloatArray, int, float, float, bool]:
        model, data = self.model, self.data
        lo, hi = self.limits.safe_lower, self.limits.safe_upper
        eye = np.eye(6)
        pos_err = rot_err = float("inf")
        for iteration in range(max_iterations + 1):
            pin.forwardKinematics(model, data, q)
            current = pin.updateFramePlacement(model, data, fid)
            error_se3 = current.actInv(goal)  # the goal seen from the current frame
            error = pin.log6(error_se3).vector
            pos_err = float(np.linalg.norm(error_se3.translation))
            rot_err = float(np.linalg.norm(error[3:]))
            if pos_err < position_tolerance and rot_err < rotation_tolerance:
                return q, iteration, pos_err, rot_err, True
            if iteration == max_iterations:
                break
            jac = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL)
            # d log(current^-1 goal) / dq = -Jlog6(error^-1) J: we step so the error shrinks.
            jac = pin.Jlog6(error_se3.inverse()) @ jac
            lam = damping * float(error @ error) + 1e-9
            step = jac.T @ np.linalg.solve(jac @ jac.T + lam * eye, error)
            norm = float(np.linalg.norm(step))
            if norm > _MAX_STEP:  # a long step across a singularity overshoots into a limit
                step *= _MAX_STEP / norm
            q = np.clip(q + step, lo, hi)
        return q, max_iterations, pos_err, rot_err, False

    # --- actions to targets -----------------------------------------------------------------

    def joint_action_to_target(
        self,
        action: npt.ArrayLike,
        *,
        hold_q: npt.ArrayLike | None = None,
        hold_gripper: float | None = None,
    ) -> JointTarget:
        """A joint action (6 joints rad + gripper m) through the limits and keep-out.

        Out-of-limit joints and gripper are clamped (``clamped`` says so); a non-finite action or
        one that puts the arm into a keep-out box is refused. A refused target echoes
        ``hold_q``/``hold_gripper`` (the caller's previous target; rest pose if not given).
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            return self._refused("joint action must be 7 finite numbers", hold_q, hold_gripper)
        q = self.limits.clamp(a[:6])
        gripper = self.limits.clamp_gripper(float(a[6]))
        clamped = bool(np.any(q != a[:6])) or gripper != float(a[6])
        return self._checked(q, gripper, clamped, None)

    def pose_action_to_target(
        self,
        action: npt.ArrayLike,
        q_current: npt.ArrayLike,
        *,
        frame: PoseFrame = "flange",
        hold_gripper: float | None = None,
    ) -> JointTarget:
        """An end-effector action (x y z m, roll pitch yaw rad, gripper m) through IK.

        ``frame`` says which frame the pose is of: the flange (what the arm reports, so what
        datasets recorded from its end-pose feedback hold) or the TCP. IK warm-starts from the
        current joints; a pose IK cannot reach is refused, not approximated.
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        current = np.asarray(q_current, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            return self._refused("pose action must be 7 finite numbers", current, hold_gripper)
        result = self.ik(
            pose_from_xyz_rpy(a[:3], a[3:6]), current, frame=frame, max_seeds=HOT_PATH_SEEDS
        )
        if not result.converged:
            return JointTarget(
                current, self._hold_gripper(hold_gripper), False, False,
                f"IK did not converge (position error {result.position_error * 1e3:.2f} mm)",
                result,
            )  # fmt: skip
        gripper = self.limits.clamp_gripper(float(a[6]))
        return self._checked(result.q, gripper, gripper != float(a[6]), result)

    def _checked(
        self, q: FloatArray, gripper: float, clamped: bool, ik: IkResult | None
    ) -> JointTarget:
        hits = tuple(self.keep_out_hits(q))
        if hits:
            reason = f"{hits[0].point} would enter keep-out box {hits[0].box}"
            return JointTarget(q, gripper, False, clamped, reason, ik, hits)
        return JointTarget(q, gripper, True, clamped, "", ik)

    def _hold_gripper(self, hold_gripper: float | None) -> float:
        if hold_gripper is None:
            return self.profile.safety.rest_gripper_width
        return self.limits.clamp_gripper(hold_gripper)

    def _refused(
        self, reason: str, hold_q: npt.ArrayLike | None, hold_gripper: float | None
    ) -> JointTarget:
        keep = self._rest.copy() if hold_q is None else np.asarray(hold_q, dtype=np.float64)
        if keep.shape != (6,) or not np.all(np.isfinite(keep)):
            keep = self._rest.copy()
        return JointTarget(keep, self._hold_gripper(hold_gripper), False, False, reason)
