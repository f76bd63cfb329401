"""The bridge cuts its cameras' images the way the served policy was trained: the server's
``views`` extra (workspace crop, wrist crop) reaches the contract, the real cameras and the
simulated ones, and the robot side's cut equals the policy's transform."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.cameras import PolicyViews, RealCameras, letterbox, policy_view
from cueflow_rt.bridge.errors import CameraError, ServerSpecMismatchError
from cueflow_rt.bridge.server_check import check_server
from cueflow_rt.config import ArmProfile, load_arm_profile
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.policy.config import BaseConfig, tiny_base_config
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.sim.workspace import WORKSPACE_ROI
from cueflow_rt.steer.predictor import ChunkPredictor

EMULATED = load_arm_profile("piper_emulated")


class _Still:
    def __init__(self, name: str, frame: np.ndarray) -> None:
        self.name, self.frame = name, frame

    def read(self) -> np.ndarray:
        return self.frame

    def close(self) -> None:
        pass


def _frames() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    third = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    return third, wrist


def test_the_robot_sides_cuts_equal_the_policys_transforms() -> None:
    third, wrist = _frames()
    config = BaseConfig(third_person_roi=WORKSPACE_ROI, wrist_fit="crop")
    np.testing.assert_array_equal(
        policy_view(third, 64, WORKSPACE_ROI), config.image_transform(1280, 720).apply(third)
    )
    np.testing.assert_array_equal(
        policy_view(wrist, 64, fit="crop"), config.image_transform(640, 480, "wrist").apply(wrist)
    )
    plain = PolicyImageTransform(1280, 720, 64, 64, 4)
    np.testing.assert_array_equal(policy_view(third, 64), plain.apply(third))
    np.testing.assert_array_equal(policy_view(third, 64), letterbox(third, 64))


def test_real_cameras_cut_as_the_views_say() -> None:
    third, wrist = _frames()
    views = PolicyViews(WORKSPACE_ROI, "crop", 4)
    capture = RealCameras(_Still("tp", third), _Still("wr", wrist), 64, views).capture(
        0.0, full_frame=True
    )
    np.testing.assert_array_equal(capture.views[0], policy_view(third, 64, WORKSPACE_ROI))
    np.testing.assert_array_equal(capture.views[1], policy_view(wrist, 64, fit="crop"))
    assert capture.first_frame is third  # System 2 still grounds on the full frame


def test_a_region_outside_the_camera_frame_is_a_camera_error() -> None:
    _, wrist = _frames()
    with pytest.raises(CameraError, match="outside"):
        policy_view(wrist, 64, WORKSPACE_ROI)  # a 640x480 camera cannot hold it


def _served(config: BaseConfig) -> CueSteeredPolicy:
    from cueflow_rt.grounding import OfflineBackend

    return CueSteeredPolicy(ChunkPredictor(CueflowVLA(config), seed=0), OfflineBackend())


def test_the_server_announces_its_views_and_the_contract_carries_them() -> None:
    config = tiny_base_config(third_person_roi=WORKSPACE_ROI, wrist_fit="crop")
    served = _served(config)
    assert served.action_spec.extras["views"] == config.view_options
    contract = check_server(served.action_spec, served.observation_spec, EMULATED)
    assert contract.views == PolicyViews(WORKSPACE_ROI, "crop", config.cue_patch)
    # A server with the defaults (every shipped checkpoint) announces letterbox.
    plain = _served(tiny_base_config())
    default = check_server(plain.action_spec, plain.observation_spec, EMULATED).views
    assert default == PolicyViews(None, "letterbox", 4)


def test_a_server_that_says_nothing_of_views_is_letterboxed() -> None:
    assert PolicyViews.from_extras(64, {}) == PolicyViews()


@pytest.mark.parametrize(
    "views",
    [{"third_person_roi": [1, 2, 3]}, {"wrist_fit": "stretch"}, {"third_person_roi": "all"}],
)
def test_malformed_views_refuse_the_server(views: dict[str, object]) -> None:
    served = _served(tiny_base_config())
    extras = {**served.action_spec.extras, "views": views}
    spec = dataclasses.replace(served.action_spec, extras=extras)
    with pytest.raises(ServerSpecMismatchError, match="views"):
        check_server(spec, served.observation_spec, EMULATED)


def test_the_demos_sim_cameras_render_what_the_recording_rendered(
    kinematics: PiperKinematics, profile: ArmProfile
) -> None:
    """A checkpoint trained on cropped corpora is demoed with the same crop."""
    from cueflow_rt.demo.sim_cameras import SimSide
    from cueflow_rt.sim.record import RecordConfig, Recorder
    from cueflow_rt.sim.rules import Outcome
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    scene = build_scene(Setting.I, 5, Viewpoint.TRAINING, CameraSetup.from_profiles())
    views = PolicyViews(WORKSPACE_ROI, "crop", 4)
    side = SimSide(scene, kinematics, 64, lambda _: Outcome.RUNNING, views)
    recorder = Recorder(
        kinematics, profile, RecordConfig(third_person_roi=WORKSPACE_ROI, wrist_fit="crop")
    )
    recorded = recorder.observe(scene, 0).transpose(0, 2, 3, 1)
    np.testing.assert_array_equal(side.capture(0.0, full_frame=False).views, recorded)
    letterboxed = Recorder(kinematics, profile).observe(scene, 0).transpose(0, 2, 3, 1)
    assert not np.array_equal(recorded[0], letterboxed[0])
