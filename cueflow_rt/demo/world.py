"""The embedded default's world: a seeded delivery scene, its instructed bag, the PiPER emulator
whose joints are the sim arm's, and the sim's cameras and rules for the bridge.

The instructed bag (the one the rules count as a success) is read from the instruction the way
System 2 parses it (an order number, else a descriptor word) and looked up in the scene's ground
truth; an instruction that names no bag of the scene leaves the scene's own target, and the
server's grounding then refuses the task before anything moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.cameras import PolicyViews
from cueflow_rt.bridge.observation_loop import StateSource
from cueflow_rt.config import ArmProfile
from cueflow_rt.demo.sim_cameras import SimSide, emulator_sync, feedback_sync
from cueflow_rt.grounding.instruction import ParsedInstruction, parse_instruction
from cueflow_rt.sim.realtime import EmulatedArmWorld
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld

__all__ = ["SimTask", "instructed_bag", "setting_for"]


def setting_for(instruction: str, default: Setting = Setting.III) -> Setting:
    parsed = parse_instruction(instruction)
    if isinstance(parsed, ParsedInstruction) and parsed.target.setting is not None:
        return parsed.target.setting
    return default


def instructed_bag(scene: Scene, instruction: str) -> str | None:
    parsed = parse_instruction(instruction)
    if not isinstance(parsed, ParsedInstruction):
        return None
    target = parsed.target
    for bag in scene.world.bags:
        if target.tag_value is not None:
            if bag.spec.tag_value == target.tag_value:
                return bag.name
        elif bag.spec.descriptor.value == target.descriptor:
            return bag.name
    return None


@dataclass(eq=False)
class SimTask:
    scene: Scene
    instruction: str
    target: str
    image_size: int
    world: SimWorld
    kinematics: PiperKinematics
    emulator: PiperEmulator | None = None
    views: PolicyViews = field(default_factory=PolicyViews)  # the server policy's image cuts
    _side: SimSide | None = field(default=None, repr=False)

    @classmethod
    def build(
        cls, instruction: str, setting: str | Setting, seed: int, profile: ArmProfile,
        image_size: int, views: PolicyViews | None = None,
    ) -> SimTask:  # fmt: skip
        s = setting if isinstance(setting, Setting) else Setting(setting)
        scene = build_scene(s, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())
        target = instructed_bag(scene, instruction) or scene.target
        kinematics = PiperKinematics(profile)
        world = SimWorld(scene, kinematics, profile, target=target)
        return cls(scene, instruction, target, image_size, world, kinematics,
                   views=views or PolicyViews())  # fmt: skip

    @property
    def waiting_q(self) -> np.ndarray:
        return np.asarray(self.scene.world.arm.q, dtype=np.float64).copy()

    def start_emulator(self, profile: ArmProfile, channel: str | None = None) -> PiperEmulator:
        """An emulated PiPER on python-can's virtual bus, standing in the scene's waiting pose
        with the scene's gripper opening (the state every demonstration starts from)."""
        if self.emulator is not None:
            raise RuntimeError("the emulator is already running")
        bus = can.Bus(interface="virtual", channel=channel or profile.can.channel)
        opening = float(self.scene.world.arm.gripper_opening)
        self.emulator = PiperEmulator(bus, profile, q0=self.waiting_q, gripper_width=opening)
        self.emulator.start()
        return self.emulator

    def stop_emulator(self) -> None:
        if self.emulator is not None:
            self.emulator.stop()
            self.emulator.bus.shutdown()

    def side(self, emulator: PiperEmulator | None, states: StateSource | None = None) -> SimSide:
        """The cameras and judge (one object, built once): synced from the in-process emulator,
        or from ``states`` (the bridge's feedback) when the emulator runs elsewhere."""
        if self._side is None:
            if emulator is not None:
                sync = emulator_sync(EmulatedArmWorld(self.world, emulator))
            elif states is not None:
                sync = feedback_sync(self.world, states)
            else:
                raise ValueError("the sim's cameras need the emulator or the bridge's feedback")
            render_kinematics = PiperKinematics(self.kinematics.profile)
            self._side = SimSide(self.scene, render_kinematics, self.image_size, sync, self.views)
        return self._side
