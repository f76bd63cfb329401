"""Grasp, release and success rules (the paper's binary task success).

The gripper closing around a bag's grasp region (the handle) attaches the bag; while attached the
bag moves rigidly with the gripper; opening releases it, and it settles straight down onto the
crate floor (delivered) or the table. Success: the instructed bag is in the crate within the
episode's time limit. Failure: another bag is picked, a delivered bag is picked out of the crate
again, or time runs out. The first decisive event ends the episode; later steps change nothing.

The rules read the arm pose through a ``TcpModel`` (``cueflow_rt.arm`` kinematics) and mutate the
``WorldState``: the stepping code calls ``EpisodeJudge.step`` after moving the arm.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cueflow_rt.sim.geometry import Array, Pose, rot_z
from cueflow_rt.sim.objects import Bag, WorldState


class TcpModel(Protocol):
    def tcp_pose(self, q: Array) -> Array: ...  # (4, 4), z along the approach, jaws along y


@dataclass(frozen=True)
class GraspRules:
    grasp_radius_m: float = 0.03  # TCP within this of the handle centre
    # The jaws close along the gripper's y axis; they must straddle the handle's thin (x) side.
    jaw_alignment_deg: float = 35.0
    closed_below_m: float = 0.02  # a gripper opening below this holds a bag
    released_above_m: float = 0.04  # a held bag drops once the opening exceeds this
    time_limit_s: float = 60.0

    def is_closed(self, opening_m: float) -> bool:
        """Whether a gripper this far open counts as closed (holds a bag if one is in its jaws)."""
        return opening_m < self.closed_below_m


def jaw_misalignment_deg(tcp: Pose, bag: Bag) -> float:
    """The angle between the jaws' closing axis and the bag's thin side (0-90 deg): 0 when the
    jaws straddle the handle as they must."""
    jaw_axis = tcp.rotation[:, 1]
    thin_axis = bag.pose.rotation[:, 0]
    return float(np.degrees(np.arccos(min(1.0, abs(float(jaw_axis @ thin_axis))))))


class Outcome(enum.Enum):
    RUNNING = "running"
    SUCCESS = "success"
    WRONG_BAG = "wrong_bag"  # another bag was picked
    REPICKED = "repicked"  # a delivered bag was taken out of the crate
    TIMEOUT = "timeout"


@dataclass
class EpisodeJudge:
    """Applies the rules step by step for one instructed target."""

    target: str
    rules: GraspRules = field(default_factory=GraspRules)
    outcome: Outcome = Outcome.RUNNING
    events: list[str] = field(default_factory=list)
    _was_closed: bool = False

    def step(self, world: WorldState, arm: TcpModel) -> Outcome:
        tcp = Pose.from_matrix(arm.tcp_pose(world.arm.q))
        closed = self.rules.is_closed(world.arm.gripper_opening)
        if world.attached_bag is None:
            if closed and not self._was_closed:
                bag = self._bag_in_jaws(world, tcp)
                if bag is not None:
                    self._attach(world, bag, tcp)
        else:
            held = world.bag(world.attached_bag)
            assert world.attach_offset is not None
            held.pose = tcp.compose(world.attach_offset)
            if world.arm.gripper_opening > self.rules.released_above_m:
                self._release(world, held)
        self._was_closed = closed
        if self.outcome is Outcome.RUNNING and world.time_s > self.rules.time_limit_s:
            self._decide(Outcome.TIMEOUT, f"time limit {self.rules.time_limit_s:.0f} s passed")
        return self.outcome

    def _bag_in_jaws(self, world: WorldState, tcp: Pose) -> Bag | None:
        best: tuple[float, Bag] | None = None
        for bag in world.bags:
            grasp = bag.grasp_point
            distance = float(np.linalg.norm(grasp - tcp.position))
            if distance > self.rules.grasp_radius_m:
                continue
            if jaw_misalignment_deg(tcp, bag) > self.rules.jaw_alignment_deg:
                continue
            if best is None or distance < best[0]:
                best = (distance, bag)
        return None if best is None else best[1]

    def _attach(self, world: WorldState, bag: Bag, tcp: Pose) -> None:
        world.attached_bag = bag.name
        world.attach_offset = tcp.inverse().compose(bag.pose)
        self.events.append(f"{world.time_s:.2f}s grasp {bag.name}")
        if bag.name in world.delivered:
            world.delivered.remove(bag.name)
            self._decide(Outcome.REPICKED, f"{bag.name} was taken out of the crate")
        elif bag.name != self.target:
            self._decide(Outcome.WRONG_BAG, f"picked {bag.name}, not {self.target}")

    def _release(self, world: WorldState, bag: Bag) -> None:
        world.attached_bag = None
        world.attach_offset = None
        # The bag settles upright below where it was let go, keeping its heading.
        heading = float(np.arctan2(bag.pose.rotation[1, 0], bag.pose.rotation[0, 0]))
        x, y = float(bag.pose.position[0]), float(bag.pose.position[1])
        box = world.drop_box
        inside = box.contains(np.array([x, y, box.pose.position[2] + box.wall]))
        z = box.pose.position[2] + box.wall if inside else 0.0
        bag.pose = Pose(rot_z(heading), np.array([x, y, z]))
        self.events.append(
            f"{world.time_s:.2f}s release {bag.name} {'in crate' if inside else 'on table'}"
        )
        if inside:
            world.delivered.append(bag.name)
            if bag.name == self.target:
                self._decide(Outcome.SUCCESS, f"{bag.name} delivered")

    def _decide(self, outcome: Outcome, why: str) -> None:
        if self.outcome is Outcome.RUNNING:
            self.outcome = outcome
            self.events.append(f"outcome {outcome.value}: {why}")
