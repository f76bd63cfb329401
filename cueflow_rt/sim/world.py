"""Stepping the delivery world: fast (data generation, evaluation) at the policy's action rate.

One ``step(target)`` is one action step (1/15 s): the 7-value joint target (six joints rad, the
gripper opening m) goes through the same ``Smoother`` the robot bridge runs, at its 200 Hz
command rate, and the arm state is the smoother's output after each tick. The grasp and success
rules (``EpisodeJudge``) run after every tick, so a gripper that closes and re-opens within one
action step still counts. Nothing here reads a clock: the run is as fast as the CPU and the same
from the same scene and targets.

Why the ``Smoother`` and not ``PiperDynamics``: the smoother is what turns a 15 Hz target into the
200 Hz command stream on the robot (the part of the pipeline the policy's actions go through);
the firmware then tracks those commands with a lag of a few tens of milliseconds. The emulator's
dynamics add that lag plus the firmware's enable/mode state machine, which the real-time mode
(the PiPER emulator over CAN, another module) exercises anyway. For demonstrations and fast
evaluation the commanded position is taken as the arm's position (a stiff position servo).

The real-time mode drives the same world through ``apply_arm_state`` with the emulator's joint
feedback instead of ``step``: the world's arm state is plain ``ArmState`` (q, gripper opening).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.arm.smoothing import Smoother
from cueflow_rt.config import ArmProfile
from cueflow_rt.sim.rules import EpisodeJudge, GraspRules, Outcome
from cueflow_rt.sim.scene import Scene

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class StepResult:
    step: int  # action steps taken so far
    time_s: float
    outcome: Outcome

    @property
    def done(self) -> bool:
        return self.outcome is not Outcome.RUNNING


class SimWorld:
    """One episode of a scene: the arm moved through the smoother, the rules applied.

    ``target`` is the bag the judge counts as success (the instructed bag; for a counterfactual
    demonstration, the cued one). The scene's ``WorldState`` is mutated in place.
    """

    def __init__(
        self,
        scene: Scene,
        kinematics: PiperKinematics,
        profile: ArmProfile,
        *,
        target: str | None = None,
        rules: GraspRules | None = None,
    ) -> None:
        self.scene = scene
        self.world = scene.world
        self.kinematics = kinematics
        self.judge = EpisodeJudge(target or scene.target, rules or GraspRules())
        self.command_dt = profile.rates.command_dt
        self.ticks_per_action = profile.rates.command_hz / profile.rates.action_hz
        self.smoother = Smoother(profile, self.arm_position)
        self.step_index = 0
        self._ticks = 0
        # The starting pose counts as the first state the rules see.
        self.judge.step(self.world, kinematics)

    @property
    def arm_position(self) -> FloatArray:
        """(7,) six joints (rad) and the gripper opening (m): the policy's state vector."""
        arm = self.world.arm
        return np.array([*np.asarray(arm.q, dtype=np.float64), arm.gripper_opening])

    @property
    def outcome(self) -> Outcome:
        return self.judge.outcome

    def step(self, target: npt.ArrayLike) -> StepResult:
        """One action step toward ``target`` (7 values, raw units)."""
        goal = np.asarray(target, dtype=np.float64).reshape(7)
        self.step_index += 1
        # 200 / 15 ticks is not a whole number: tick until the command clock catches up with
        # the action clock, so a step has 13 or 14 ticks and no drift accumulates.
        end_tick = round(self.step_index * self.ticks_per_action)
        while self._ticks < end_tick:
            command = self.smoother.update(goal)
            self._ticks += 1
            self._set_arm(command.position, self._ticks * self.command_dt)
        return StepResult(self.step_index, self.world.time_s, self.judge.outcome)

    def apply_arm_state(self, q: npt.ArrayLike, gripper_opening: float, time_s: float) -> Outcome:
        """Set the arm from outside (the real-time mode's emulator feedback) and apply the rules."""
        self._set_arm(np.array([*np.asarray(q, dtype=np.float64), gripper_opening]), time_s)
        return self.judge.outcome

    def _set_arm(self, position: FloatArray, time_s: float) -> None:
        self.world.arm.q = position[:6].copy()
        self.world.arm.gripper_opening = float(position[6])
        self.world.time_s = time_s
        self.judge.step(self.world, self.kinematics)
