"""The real-time mode's pipeline end to end: the scripted expert's targets go through the robot
bridge's 200 Hz tick as CAN frames to the PiPER emulator, whose arm is the sim arm; the bag is
delivered.

Bridge and emulator run in lockstep (tests/deploy_fakes.Lockstep: one clock, one 5 ms period
per step for both), so the episode plays out the same on a busy machine as on an idle one: in
real time, a starved emulator thread lagged the expert's plan clock and the bag was released
short of the crate. The assertions are on the outcome, not on durations.
"""

from __future__ import annotations

import numpy as np
import pytest
from deploy_fakes import Lockstep

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.expert import ScriptedExpert
from cueflow_rt.sim.realtime import EmulatedArmWorld
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld


@pytest.mark.slow
def test_expert_delivers_through_bridge_can_and_emulator() -> None:
    profile = load_arm_profile("piper_emulated")
    kinematics = PiperKinematics.from_profile("piper")
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # Start from the profile's rest pose: the sim's folded waiting pose puts the gripper inside
    # the profile's `piper_base` keep-out box, and the bridge (rightly) moves nothing from there.
    scene.world.arm.q = np.array(profile.safety.rest_pose, dtype=np.float64)
    rig = Lockstep(profile, list(scene.world.arm.q))
    try:
        rig.start()
        rig.lock()
        bridge = rig.bridge
        assert bridge.queue is not None
        world = EmulatedArmWorld(SimWorld(scene, kinematics, profile), rig.emulator)
        expert = ScriptedExpert(kinematics)
        expert.reset(scene.world, scene.target)
        action_period = 1.0 / profile.rates.action_hz
        t0 = next_action = rig.clock()
        for _ in range(int(30.0 * profile.rates.command_hz)):  # 30 s of arm time at most
            now = rig.clock()
            if now >= next_action:
                next_action = now + action_period
                if world.sync(now - t0) is not Outcome.RUNNING:
                    break
                target = expert.act(world.arm_position).astype(np.float32)
                bridge.push_chunk(np.repeat(target[None], 4, axis=0), bridge.queue.next_step)
            rig.step()
        assert world.world.outcome is Outcome.SUCCESS, world.world.judge.events
        assert not bridge.fault_counts, bridge.fault_counts  # no hold, timeout or e-stop
    finally:
        rig.close()
