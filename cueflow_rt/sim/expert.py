"""The scripted expert: reach above a bag's handle, descend, close, lift, carry, release.

The expert is allowed the simulator's ground truth (the bag's pose, the crate's place): it is the
teacher, not the student. Its output is what a policy outputs, a 7-value joint target per action
step (15 Hz), so its demonstrations are (observation, action) pairs in the policy's own units.

Plan: key poses are solved once per episode by IK (warm-started along the path), then walked
phase by phase. Free moves (rest to above the bag, lifted bag to above the crate) interpolate in
joint space; the descent and the lift follow a straight vertical line in Cartesian space (IK per
waypoint), so the fingers come down onto the handle and not through the bag. A phase ends when
the arm has caught up with its last target (the smoother lags a target by a few steps), which
keeps the gripper from closing before the jaws are round the handle.

Grasp orientation: the jaws close along the gripper's y axis and must straddle the handle's thin
side (the bag's x axis, within ``GraspRules.jaw_alignment_deg``). Straight down is out of reach for
far bags (joint 5 ends at its limit), so the approach axis is tipped outward from the base by the
smallest pitch that IK reaches; the jaw axis is the bag's x axis projected onto the plane normal
to the approach, so the misalignment is never more than that pitch.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.sim.objects import Bag, WorldState

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ExpertConfig:
    approach_height_m: float = 0.08  # pre-grasp: this far above the handle centre
    carry_height_m: float = 0.30  # TCP height while carrying (the bag clears the crate walls)
    lift_height_m: float = 0.12  # straight-up lift above the grasp before the free move
    cartesian_step_m: float = 0.012  # per action step on the straight segments (0.18 m/s)
    joint_speed_rad_s: float = 0.7  # free moves; below the smoother's 1.0 rad/s
    open_width_m: float = 0.07
    closed_width_m: float = 0.0
    # A phase's last target counts as reached within these (rad, m).
    settle_joint_rad: float = 0.01
    settle_gripper_m: float = 0.003
    max_settle_steps: int = 30  # give up waiting (the episode then likely fails: recorded so)
    # Approach tilt at the grasp, tried in order; below the 35 deg the jaw rule allows.
    pitches_deg: tuple[float, ...] = (0.0, 10.0, 16.0, 21.0, 25.0, 28.0, 31.0, 33.0)
    extra_tilts_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)  # above the handle, lifted
    drop_bottom_m: float = 0.12  # bag bottom over the crate (its walls are 0.10 high)
    drop_tilts_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)
    drop_yaws_deg: tuple[float, ...] = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0)
    action_hz: float = 15.0


class Phase(enum.Enum):
    REACH = "reach"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    CARRY = "carry"
    RELEASE = "release"
    DONE = "done"


class PlanError(CueflowError, RuntimeError):
    """No reachable grasp or drop pose for this bag (the scene is skipped, and counted)."""


@dataclass
class _Segment:
    phase: Phase
    targets: list[FloatArray]  # 7-value joint targets, one per action step


@dataclass
class ExpertPlan:
    bag: str
    segments: list[_Segment]
    pitch_deg: float = 0.0


def grasp_rotation(bag: Bag, base_xy: FloatArray, pitch_rad: float) -> FloatArray:
    """TCP rotation (columns x, y, z) for grasping ``bag``: z down tipped outward by ``pitch``,
    y (the jaw axis) along the bag's thin side as far as that allows."""
    centre = bag.pose.position[:2]
    radial = centre - base_xy
    norm = float(np.linalg.norm(radial))
    radial = radial / norm if norm > 1e-6 else np.array([1.0, 0.0])
    out = np.array([radial[0], radial[1], 0.0])
    z = math.sin(pitch_rad) * out + math.cos(pitch_rad) * np.array([0.0, 0.0, -1.0])
    thin = np.asarray(bag.pose.rotation[:, 0], dtype=np.float64)
    y = thin - float(thin @ z) * z
    y /= float(np.linalg.norm(y))
    # Of the two jaw directions pick the one with the smaller wrist turn from the base's
    # tangent direction (joint 6's range is narrow).
    tangent = np.array([-radial[1], radial[0], 0.0])
    if float(y @ tangent) < 0:
        y = -y
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _rotation_about(axis: FloatArray, angle_deg: float) -> FloatArray:
    """Rodrigues' rotation about ``axis`` (any length; none when it is zero)."""
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:
        return np.eye(3)
    k = axis / norm
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = math.radians(angle_deg)
    out: FloatArray = np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * (cross @ cross)
    return out


class ScriptedExpert:
    def __init__(self, kinematics: PiperKinematics, config: ExpertConfig | None = None) -> None:
        self.kinematics = kinematics
        self.config = config or ExpertConfig()
        self.plan: ExpertPlan | None = None
        self._segment = 0
        self._index = 0
        self._waited = 0

    # -- planning -------------------------------------------------------------------------------

    def _ik(
        self, pose: FloatArray, seed: FloatArray, *, seeds: int | None = 4
    ) -> FloatArray | None:
        result = self.kinematics.ik(pose, seed, max_seeds=seeds)
        return result.q if result.converged else None

    def _pose(self, rotation: FloatArray, position: FloatArray) -> FloatArray:
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = position
        return pose

    def _line(
        self,
        rotation_at: Callable[[float], FloatArray],
        start: FloatArray,
        end: FloatArray,
        q0: FloatArray,
        width: float,
    ) -> list[FloatArray] | None:
        """Straight TCP line from ``start`` to ``end``, orientation ``rotation_at(s)`` for s in
        [0, 1] along it, IK warm-started from the previous waypoint."""
        n = max(1, math.ceil(float(np.linalg.norm(end - start)) / self.config.cartesian_step_m))
        out, q = [], q0
        for i in range(1, n + 1):
            s = i / n
            solved = self._ik(self._pose(rotation_at(s), start + (end - start) * s), q, seeds=2)
            if solved is None:
                return None
            q = solved
            out.append(np.array([*q, width]))
        return out

    def _joint_move(self, q0: FloatArray, q1: FloatArray, width: float) -> list[FloatArray]:
        step = self.config.joint_speed_rad_s / self.config.action_hz
        n = max(1, math.ceil(float(np.max(np.abs(q1 - q0))) / step))
        # Smoothstep timing: slow at both ends, as a person would move a teach pendant.
        s = [3 * (i / n) ** 2 - 2 * (i / n) ** 3 for i in range(1, n + 1)]
        return [np.array([*(q0 + (q1 - q0) * si), width]) for si in s]

    def _hold(self, q: FloatArray, width: float, phase: Phase) -> _Segment:
        return _Segment(phase, [np.array([*q, width])])

    def make_plan(self, world: WorldState, bag_name: str) -> ExpertPlan:
        cfg = self.config
        bag = world.bag(bag_name)
        grasp = bag.grasp_point
        above = grasp + np.array([0.0, 0.0, cfg.approach_height_m])
        lifted = grasp + np.array([0.0, 0.0, cfg.lift_height_m])
        q_start = np.asarray(world.arm.q, dtype=np.float64)

        def rotation(pitch_deg: float) -> FloatArray:
            return grasp_rotation(bag, np.zeros(2), math.radians(pitch_deg))

        for pitch in cfg.pitches_deg:
            q_grasp = self._ik(self._pose(rotation(pitch), grasp), q_start, seeds=None)
            if q_grasp is None:
                continue
            # Above the handle (and lifted) the wrist may need more tilt than at the grasp: the
            # tilt changes along the vertical line, reaching the grasp's at the handle.
            for extra in cfg.extra_tilts_deg:
                p_far = pitch + extra

                def descending(s: float, p0: float = p_far, p1: float = pitch) -> FloatArray:
                    return rotation(p0 + (p1 - p0) * s)

                def lifting(s: float, p0: float = pitch, p1: float = p_far) -> FloatArray:
                    return rotation(p0 + (p1 - p0) * s)

                q_above = self._ik(self._pose(rotation(p_far), above), q_grasp, seeds=None)
                if q_above is None:
                    continue
                descend = self._line(descending, above, grasp, q_above, cfg.open_width_m)
                if descend is None:
                    continue
                q_handle = descend[-1][:6]  # where the descent ends (the grasp's warm start)
                lift = self._line(lifting, grasp, lifted, q_handle, cfg.closed_width_m)
                if lift is None:
                    continue
                q_lift = lift[-1][:6]
                bag_in_tcp = np.linalg.inv(self._pose(rotation(pitch), grasp)) @ bag.pose.matrix()
                q_drop = self._carry(world, bag, rotation(p_far), bag_in_tcp, q_lift)
                if q_drop is None:
                    continue
                segments = [
                    _Segment(Phase.REACH, self._joint_move(q_start, q_above, cfg.open_width_m)),
                    _Segment(Phase.DESCEND, descend),
                    self._hold(q_handle, cfg.closed_width_m, Phase.CLOSE),
                    _Segment(Phase.LIFT, lift),
                    _Segment(Phase.CARRY, self._joint_move(q_lift, q_drop, cfg.closed_width_m)),
                    self._hold(q_drop, cfg.open_width_m, Phase.RELEASE),
                ]
                return ExpertPlan(bag_name, segments, pitch)
        raise PlanError(f"no reachable grasp of {bag_name} at pitches {cfg.pitches_deg}")

    def _carry(
        self,
        world: WorldState,
        bag: Bag,
        rotation: FloatArray,
        bag_in_tcp: FloatArray,
        q_lift: FloatArray,
    ) -> FloatArray | None:
        """Joints that hold the bag's origin above the crate's centre, its bottom at
        ``drop_bottom_m``: released there, it settles in the middle of the crate.

        Orientations tried: the lift's, turned about the vertical by the base's own turn from
        the bag to the crate (the wrist then barely moves) plus offsets, each at the lift's tilt
        and at more tilt (near the base the wrist cannot point the gripper down steeply)."""
        cfg = self.config
        box = world.drop_box.pose.position
        bag_goal = np.array([box[0], box[1], cfg.drop_bottom_m])
        bag_xy = bag.pose.position[:2]
        turn = math.atan2(box[1], box[0]) - math.atan2(bag_xy[1], bag_xy[0])
        offset = bag_in_tcp[:3, 3]
        for tilt_deg in cfg.drop_tilts_deg:
            tilt = _rotation_about(np.cross(np.array([0.0, 0.0, 1.0]), rotation[:, 2]), tilt_deg)
            for offset_deg in cfg.drop_yaws_deg:
                yaw = turn + math.radians(offset_deg)
                r = _rotation_about(np.array([0.0, 0.0, 1.0]), math.degrees(yaw)) @ tilt @ rotation
                position = bag_goal - r @ offset
                q = self._ik(self._pose(r, position), q_lift, seeds=None)
                if q is not None:
                    return q
        return None

    # -- acting ---------------------------------------------------------------------------------

    def reset(self, world: WorldState, bag_name: str) -> ExpertPlan:
        self.plan = self.make_plan(world, bag_name)
        self._segment = self._index = self._waited = 0
        return self.plan

    @property
    def phase(self) -> Phase:
        if self.plan is None or self._segment >= len(self.plan.segments):
            return Phase.DONE
        return self.plan.segments[self._segment].phase

    @property
    def holding(self) -> bool:
        """Whether the current segment's targets are out and the expert waits for the arm."""
        if self.plan is None or self._segment >= len(self.plan.segments):
            return True
        return self._index >= len(self.plan.segments[self._segment].targets)

    def act(self, arm_position: FloatArray) -> FloatArray:
        """The next 7-value joint target, given the arm's measured state (7,)."""
        if self.plan is None:
            raise RuntimeError("reset() the expert with a scene first")
        segments = self.plan.segments
        if self._segment >= len(segments):
            return segments[-1].targets[-1].copy()
        segment = segments[self._segment]
        if self._index < len(segment.targets):
            target = segment.targets[self._index]
            self._index += 1
            return target.copy()
        # The segment's targets are out: hold the last until the arm has caught up.
        last = segment.targets[-1]
        if self._settled(arm_position, last) or self._waited >= self.config.max_settle_steps:
            self._segment += 1
            self._index = self._waited = 0
            return self.act(arm_position)
        self._waited += 1
        return last.copy()

    def _settled(self, arm_position: FloatArray, target: FloatArray) -> bool:
        error = np.abs(np.asarray(arm_position) - target)
        cfg = self.config
        return bool(np.all(error[:6] <= cfg.settle_joint_rad) and error[6] <= cfg.settle_gripper_m)
