"""The real-time mode end to end: the scripted expert's targets go through the robot bridge's
200 Hz tick as CAN frames to the PiPER emulator, whose arm is the sim arm; the bag is delivered.

Runs in real time (an episode is about 8 s of sim time); the assertions are on the outcome and
on what reached the bus, not on durations.
"""

from __future__ import annotations

import dataclasses
import uuid

import can
import numpy as np
import pytest

from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.expert import ScriptedExpert
from cueflow_rt.sim.realtime import EmulatedArmWorld
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_expert_delivers_through_bridge_can_and_emulator() -> None:
    profile = load_arm_profile("piper_emulated")
    # In-process emulator threads share the GIL with this test: a feedback timeout with margin.
    profile = dataclasses.replace(
        profile, safety=dataclasses.replace(profile.safety, feedback_stale_timeout_s=0.25)
    )
    kinematics = PiperKinematics.from_profile("piper")
    scene = build_scene(Setting.I, 0, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # Start from the profile's rest pose: the sim's folded waiting pose puts the gripper inside
    # the profile's `piper_base` keep-out box, and the bridge (rightly) moves nothing from there.
    scene.world.arm.q = np.array(profile.safety.rest_pose, dtype=np.float64)
    channel = f"realtime-{uuid.uuid4().hex}"
    emulator = PiperEmulator(
        can.Bus(interface="virtual", channel=channel), profile, q0=scene.world.arm.q
    )
    bridge = ArmBridge(profile, can.Bus(interface="virtual", channel=channel))
    world = EmulatedArmWorld(SimWorld(scene, kinematics, profile), emulator)
    expert = ScriptedExpert(kinematics)
    expert.reset(scene.world, scene.target)
    action_period = 1.0 / profile.rates.action_hz
    state = {"next": 0.0, "t0": None}
    emulator.start()
    try:
        bridge.configure()
        bridge.activate()
        assert bridge.queue is not None

        def on_tick(_: object) -> None:
            now = bridge.clock()
            if state["t0"] is None:
                state["t0"] = now
            if now < state["next"]:
                return
            state["next"] = now + action_period
            world.sync(now - state["t0"])
            target = expert.act(world.arm_position).astype(np.float32)
            assert bridge.queue is not None
            bridge.push_chunk(np.repeat(target[None], 4, axis=0), bridge.queue.next_step)

        bridge.run(
            30.0,
            on_tick=on_tick,
            until=lambda: world.world.outcome is not Outcome.RUNNING,
            handle_signals=False,
        )
        assert world.world.outcome is Outcome.SUCCESS, world.world.judge.events
        assert emulator.counters is not None
    finally:
        bridge.close()
        emulator.stop()
        emulator.bus.shutdown()
