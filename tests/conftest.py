"""Fixtures shared across the test files: the hardware profiles, the kinematics, the simulated
cameras and the renderer. Module-scoped: a test file shares one of each (the kinematics keeps
Pinocchio data between calls), and no state crosses files."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile, load_arm_profile
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


@pytest.fixture(scope="module")
def profile() -> ArmProfile:
    """The real PiPER's profile (hw_profiles/piper/arm.toml)."""
    return load_arm_profile("piper")


@pytest.fixture(scope="module")
def emulated_profile() -> ArmProfile:
    """The profile for the PiPER emulator (hw_profiles/piper_emulated)."""
    return load_arm_profile("piper_emulated")


@pytest.fixture(scope="module")
def kinematics(profile: ArmProfile) -> PiperKinematics:
    return PiperKinematics(profile)


@pytest.fixture(scope="module")
def cameras() -> CameraSetup:
    return CameraSetup.from_profiles()


@pytest.fixture(scope="module")
def renderer(kinematics: PiperKinematics) -> Renderer:
    return Renderer(kinematics)


@pytest.fixture(scope="module")
def recorder(kinematics: PiperKinematics, profile: ArmProfile) -> Recorder:
    """The simulator's observation recorder at the default image and cue sizes."""
    return Recorder(kinematics, profile)


@pytest.fixture(scope="module")
def setting_iii_frame(
    cameras: CameraSetup, renderer: Renderer
) -> tuple[Scene, npt.NDArray[np.uint8]]:
    """A setting-III scene (seed 4, training viewpoint) and its third-person frame: a request the
    served policy grounds (an order-number tag)."""
    scene = build_scene(Setting.III, 4, Viewpoint.TRAINING, cameras)
    return scene, renderer.render(scene.world, scene.third_person.camera(0)).rgb
