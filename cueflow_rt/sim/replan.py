"""A re-planning labeller beside the scripted expert: the expert's next chunk from any state.

The scripted expert (``expert.py``) walks one plan on its own clock: its label for a frame is
where the plan is, not where the arm is. A policy that drifts off the plan therefore never sees
a label that brings it back, least of all in the last centimetres. This labeller plans afresh
from the arm's actual joints at every call and answers with the next ``horizon`` joint targets:

- holding the instructed bag: move to the lift pose, carry to the drop pose, open;
- gripper open, the TCP inside the descent funnel above the handle (``funnel_radius_m``
  horizontally): a straight Cartesian line from where the TCP is to the handle's centre (the
  descent is servoed to the handle, whatever height it starts from), then close;
- at the handle (``close_within_m``): close;
- gripper (partly) closed on nothing away from the handle, or fully closed without a bag (a
  miss): open again (``reopen_steps``), then as if open (re-centre over the handle, descend);
- anywhere else: rise straight up to the approach height if below it, a joint move to the pose
  above the handle, the descent, close.

It reads the simulator's ground truth (the bag's pose), as the expert does: it labels data, it is
never a deployed method. It plans kinematics only and renders nothing. A bag that has moved since
the last plan (dropped on the table, or moved by a test) gets a new reference plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.sim.expert import ExpertConfig, ExpertPlan, Phase, ScriptedExpert
from cueflow_rt.sim.objects import WorldState
from cueflow_rt.sim.rules import GraspRules

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ReplanConfig:
    funnel_radius_m: float = 0.02  # servo the descent when the TCP is this close horizontally
    funnel_above_m: float = 0.03  # ... and at most this far above the approach height
    close_within_m: float = 0.008  # close the gripper at the handle within this
    keep_closing_within_m: float = 0.018  # a closing gripper this near the handle keeps closing
    open_tolerance_m: float = 0.005  # open means within this of the open width
    reopen_steps: int = 3
    moved_bag_m: float = 0.01  # the bag moved this far since the reference plan: re-plan


@dataclass(frozen=True)
class _Reference:
    """The key poses of a reference plan (from the arm's pose when it was made)."""

    plan: ExpertPlan
    bag_position: FloatArray
    q_above: FloatArray
    descent: list[FloatArray]
    q_lift: FloatArray
    q_drop: FloatArray
    descent_heights: FloatArray  # TCP height of each descent waypoint
    descent_rotations: list[FloatArray]  # and its orientation


class ReplanningExpert(ScriptedExpert):
    """``label(world, horizon)``: (horizon, 7) joint targets planned from the world's arm state."""

    def __init__(
        self,
        kinematics: PiperKinematics,
        config: ExpertConfig | None = None,
        replan: ReplanConfig | None = None,
        rules: GraspRules | None = None,
    ) -> None:
        super().__init__(kinematics, config)
        self.replan = replan or ReplanConfig()
        self.rules = rules or GraspRules()
        self._reference: _Reference | None = None
        self._bag = ""

    def reset(self, world: WorldState, bag_name: str) -> ExpertPlan:
        plan = super().reset(world, bag_name)
        self._bag = bag_name
        self._reference = self._reference_from(plan, world)
        return plan

    def _reference_from(self, plan: ExpertPlan, world: WorldState) -> _Reference:
        by_phase = {s.phase: s.targets for s in plan.segments}
        poses = [self.kinematics.tcp_pose(t[:6]) for t in by_phase[Phase.DESCEND]]
        return _Reference(
            plan=plan,
            bag_position=np.array(world.bag(plan.bag).pose.position, dtype=np.float64),
            q_above=by_phase[Phase.REACH][-1][:6].copy(),
            descent=[t.copy() for t in by_phase[Phase.DESCEND]],
            q_lift=by_phase[Phase.LIFT][-1][:6].copy(),
            q_drop=by_phase[Phase.CARRY][-1][:6].copy(),
            descent_heights=np.array([p[2, 3] for p in poses]),
            descent_rotations=[p[:3, :3].copy() for p in poses],
        )

    # -- labelling --------------------------------------------------------------------------------

    def label(self, world: WorldState, horizon: int) -> FloatArray:
        """The next ``horizon`` 7-value targets from the world's current state."""
        targets = self.targets_from(world)[:horizon]
        while len(targets) < horizon:
            targets.append(targets[-1].copy())
        return np.stack(targets)

    def targets_from(self, world: WorldState) -> list[FloatArray]:
        reference = self._current_reference(world)
        cfg, rp = self.config, self.replan
        q = np.asarray(world.arm.q, dtype=np.float64)
        width = float(world.arm.gripper_opening)
        if world.attached_bag == self._bag:
            return self._deliver(q)
        grasp = np.asarray(world.bag(self._bag).grasp_point, dtype=np.float64)
        offset = self.kinematics.tcp_pose(q)[:3, 3] - grasp
        distance = float(np.linalg.norm(offset))
        if width < cfg.open_width_m - rp.open_tolerance_m:
            missed = self.rules.is_closed(width)
            if distance <= rp.keep_closing_within_m and not missed:
                return [np.array([*q, cfg.closed_width_m])]
            reopen = [np.array([*q, cfg.open_width_m]) for _ in range(rp.reopen_steps)]
            return reopen + self._open_gripper_targets(q, grasp, offset, reference)
        return self._open_gripper_targets(q, grasp, offset, reference)

    def _open_gripper_targets(
        self, q: FloatArray, grasp: FloatArray, offset: FloatArray, reference: _Reference
    ) -> list[FloatArray]:
        cfg, rp = self.config, self.replan
        close = [np.array([*q, cfg.closed_width_m])]
        if float(np.linalg.norm(offset)) <= rp.close_within_m:
            return close
        horizontal = float(np.linalg.norm(offset[:2]))
        in_funnel = horizontal <= rp.funnel_radius_m and (
            -rp.close_within_m <= offset[2] <= cfg.approach_height_m + rp.funnel_above_m
        )
        if in_funnel:
            servo = self._servo_descent(q, grasp, reference)
            if servo is not None:
                return servo
        return self._approach_again(q, grasp, offset, reference)

    def _servo_descent(
        self, q: FloatArray, grasp: FloatArray, reference: _Reference
    ) -> list[FloatArray] | None:
        """A straight line from the TCP to the handle, then close. The orientation along it is
        the reference descent's at the same height (the tilt that IK reached there)."""
        cfg = self.config
        start = self.kinematics.tcp_pose(q)[:3, 3]
        heights, rotations = reference.descent_heights, reference.descent_rotations

        def rotation_at(s: float) -> FloatArray:
            z = float(start[2] + (grasp[2] - start[2]) * s)
            return rotations[int(np.argmin(np.abs(heights - z)))]

        line = self._line(rotation_at, start, grasp, q, cfg.open_width_m)
        if line is None:
            return None
        return [*line, np.array([*line[-1][:6], cfg.closed_width_m])]

    def _move(self, q0: FloatArray, q1: FloatArray, width: float) -> list[FloatArray]:
        """A joint move at the expert's free-move speed, without the smoothstep's slow start: a
        re-plan from a moving arm must not brake it at every call (the smoother limits the
        acceleration). It eases in over the last steps only."""
        step = self.config.joint_speed_rad_s / self.config.action_hz
        n = max(1, math.ceil(float(np.max(np.abs(q1 - q0))) / step))
        ease = [1 - (1 - i / n) ** 2 for i in range(1, n + 1)]
        return [np.array([*(q0 + (q1 - q0) * e), width]) for e in ease]

    def _approach_again(
        self, q: FloatArray, grasp: FloatArray, offset: FloatArray, reference: _Reference
    ) -> list[FloatArray]:
        """Up to the approach height if below it, over to the pose above the handle, the
        reference descent, close."""
        cfg = self.config
        out: list[FloatArray] = []
        start = q
        if offset[2] < cfg.approach_height_m - 0.01:
            tcp = self.kinematics.tcp_pose(q)
            top = tcp[:3, 3].copy()
            top[2] = grasp[2] + cfg.approach_height_m
            rotation = tcp[:3, :3]
            rise = self._line(lambda _s: rotation, tcp[:3, 3], top, q, cfg.open_width_m)
            if rise is not None:
                out += rise
                start = rise[-1][:6]
        out += self._move(start, reference.q_above, cfg.open_width_m)
        out += reference.descent
        out.append(np.array([*reference.descent[-1][:6], cfg.closed_width_m]))
        return out

    def _deliver(self, q: FloatArray) -> list[FloatArray]:
        """Lift (unless already lifted: a re-plan must not pull the arm back to the lift pose),
        carry, open."""
        cfg = self.config
        reference = self._reference
        assert reference is not None
        lift_z = float(self.kinematics.tcp_pose(reference.q_lift)[2, 3])
        out: list[FloatArray] = []
        start = q
        if float(self.kinematics.tcp_pose(q)[2, 3]) < lift_z - 0.02:
            out += self._move(q, reference.q_lift, cfg.closed_width_m)
            start = reference.q_lift
        out += self._move(start, reference.q_drop, cfg.closed_width_m)
        return [*out, np.array([*reference.q_drop, cfg.open_width_m])]

    def _current_reference(self, world: WorldState) -> _Reference:
        """The reference plan, made again from the arm's pose if the bag has moved (a held bag
        moves with the gripper: that is not a move)."""
        if self._reference is None:
            raise RuntimeError("reset() the labeller with a scene first")
        bag = world.bag(self._bag)
        moved = float(np.linalg.norm(bag.pose.position - self._reference.bag_position))
        if world.attached_bag != self._bag and moved > self.replan.moved_bag_m:
            self._reference = self._reference_from(self.make_plan(world, self._bag), world)
        return self._reference
