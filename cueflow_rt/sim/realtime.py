"""The real-time way to step the world: the arm is the PiPER emulator, driven only by CAN frames.

The emulated arm's joint state *is* the sim arm's state: :meth:`EmulatedArmWorld.sync` copies the
emulator's joints and gripper into the :class:`SimWorld` and applies the rules, at whatever rate
the caller runs (the demo: every action step of the robot bridge's 200 Hz loop). Nothing here
moves the arm; commands reach it only through the bus, from the bridge.
"""

from __future__ import annotations

import numpy as np

from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.world import FloatArray, SimWorld


class EmulatedArmWorld:
    def __init__(self, world: SimWorld, emulator: PiperEmulator) -> None:
        self.world = world
        self.emulator = emulator

    def sync(self, time_s: float) -> Outcome:
        """Copy the emulated arm into the world (under the emulator's lock) and judge it."""
        with self.emulator.lock:
            q = np.array(self.emulator.dynamics.q, dtype=np.float64)
            width = float(self.emulator.dynamics.gripper_width)
        return self.world.apply_arm_state(q, width, time_s)

    @property
    def arm_position(self) -> FloatArray:
        return self.world.arm_position
