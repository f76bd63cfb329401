"""What the bridge refuses before anything moves (a server whose actions or observations do not
fit the arm, a sim checkpoint on a real arm), and its cameras (OpenCV with the stereo crop, the
policy's letterbox)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from cueflow_rt.bridge.cameras import OpenCVCamera, RealCameras, letterbox
from cueflow_rt.bridge.errors import (
    CameraError,
    LinkLostError,
    ServerSpecMismatchError,
    SimCheckpointRefusedError,
)
from cueflow_rt.bridge.policy_link import Backoff
from cueflow_rt.bridge.server_check import (
    RobotExpectation,
    check_server,
    chunking_choice,
    chunking_for,
    is_real_arm,
)
from cueflow_rt.bridge.session import ServerChecker, connect_checked
from cueflow_rt.bridge.websocket_link import ClientLink
from cueflow_rt.config import load_arm_profile, load_camera_profile
from cueflow_rt.runtime.action_check import ActionSpecMismatchError
from cueflow_rt.runtime.scheduler import Mode
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
from cueflow_rt.runtime.spec import PIPER_JOINT_NAMES, ActionSpec, FieldSpec, ObservationSpec

EMULATED = load_arm_profile("piper_emulated")
REAL = load_arm_profile("piper")

GOOD_ACTIONS = ActionSpec(
    joint_names=PIPER_JOINT_NAMES,
    units=("rad",) * 6 + ("m",),
    action_rate_hz=15.0,
    horizon=16,
    zero_convention="new",
    trained_in="sim",
)
GOOD_OBS = ObservationSpec(
    arrays={
        "observation/images": FieldSpec((2, 64, 64, 3), "uint8"),
        "observation/state": FieldSpec((7,), "float32"),
        "task/first_frame": FieldSpec((-1, -1, 3), "uint8"),
    },
    text=("prompt", "task/id"),
    optional=("task/first_frame",),
)


def test_a_matching_server_is_accepted() -> None:
    contract = check_server(GOOD_ACTIONS, GOOD_OBS, EMULATED)
    assert (contract.image_size, contract.horizon, contract.trained_in) == (64, 16, "sim")


def test_the_execution_horizon_is_the_servers_or_half_the_horizon() -> None:
    declared = dataclasses.replace(GOOD_ACTIONS, execution_horizon=6)
    assert check_server(declared, GOOD_OBS, EMULATED).execution_horizon == 6
    assert check_server(GOOD_ACTIONS, GOOD_OBS, EMULATED).execution_horizon == 8  # undeclared
    # It travels in the metadata: a spec that went through the wire keeps it.
    assert ActionSpec.from_dict(declared.to_dict()).execution_horizon == 6
    assert ActionSpec.from_dict(GOOD_ACTIONS.to_dict()).execution_horizon is None
    with pytest.raises(ServerSpecMismatchError, match="execution_horizon: server declares 17"):
        check_server(dataclasses.replace(GOOD_ACTIONS, execution_horizon=17), GOOD_OBS, EMULATED)


def test_auto_chunking_is_training_time_rtc_where_the_server_offers_it_else_sync() -> None:
    trained = dataclasses.replace(
        GOOD_ACTIONS, extras={"rtc_mode": "trained", "rtc_modes": ["guided", "trained"]}
    )
    offers = check_server(trained, GOOD_OBS, EMULATED)
    plain = check_server(GOOD_ACTIONS, GOOD_OBS, EMULATED)  # declares nothing: guided only
    assert offers.rtc_modes == ("guided", "trained") and plain.rtc_modes == ("guided",)
    assert chunking_for("auto", None, offers) == (Mode.RTC, "trained")
    assert chunking_for("auto", None, plain) == (Mode.SYNC, None)
    assert chunking_for("sync", None, offers) == (Mode.SYNC, None)
    assert chunking_for("rtc", None, plain) == (Mode.RTC, None)  # the server's declared way
    assert chunking_for("auto", "guided", offers) == (Mode.RTC, "guided")
    with pytest.raises(ValueError, match="chunking"):
        chunking_for("fast", None, plain)


def test_rtc_flags_mean_rtc_chunking_and_contradict_sync() -> None:
    assert chunking_choice("auto", False, None) == "auto"
    assert chunking_choice("auto", True, None) == "rtc"
    assert chunking_choice("auto", False, "trained") == "rtc"
    with pytest.raises(ValueError, match="--chunking says sync"):
        chunking_choice("sync", False, "guided")


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"joint_names": ("joint2", "joint1", *PIPER_JOINT_NAMES[2:])}, "joint_names"),
        ({"units": ("deg",) * 6 + ("m",)}, "units"),
        ({"zero_convention": "old"}, "zero_convention"),
        ({"action_rate_hz": 10.0}, "action_rate_hz"),
        ({"horizon": 3}, "at least 4"),
        ({"normalization": "mean_std"}, "normalization"),
        ({"gripper_unit": "percent"}, "gripper_unit"),
    ],
)
def test_an_action_spec_mismatch_is_refused(change: dict[str, Any], words: str) -> None:
    server = dataclasses.replace(GOOD_ACTIONS, **change)
    with pytest.raises(ServerSpecMismatchError, match=words) as caught:
        check_server(server, GOOD_OBS, EMULATED)
    assert isinstance(caught.value, ActionSpecMismatchError)  # the runtime's typed family


def test_a_pinned_horizon_must_match_and_every_problem_is_listed() -> None:
    with pytest.raises(ServerSpecMismatchError, match="robot expects 8"):
        check_server(GOOD_ACTIONS, GOOD_OBS, EMULATED, RobotExpectation(horizon=8))
    both = dataclasses.replace(GOOD_ACTIONS, zero_convention="old", action_rate_hz=30.0)
    with pytest.raises(ServerSpecMismatchError) as caught:
        check_server(both, GOOD_OBS, EMULATED)
    assert "zero_convention" in str(caught.value) and "action_rate_hz" in str(caught.value)


def test_observations_the_bridge_cannot_send_are_refused() -> None:
    three = dataclasses.replace(
        GOOD_OBS,
        arrays={**GOOD_OBS.arrays, "observation/images": FieldSpec((3, 64, 64, 3), "uint8")},
    )
    with pytest.raises(ServerSpecMismatchError, match="3 cameras"):
        check_server(GOOD_ACTIONS, three, EMULATED)
    depth = dataclasses.replace(
        GOOD_OBS, arrays={**GOOD_OBS.arrays, "observation/depth": FieldSpec((64, 64), "float32")}
    )
    with pytest.raises(ServerSpecMismatchError, match="observation/depth"):
        check_server(GOOD_ACTIONS, depth, EMULATED)
    no_task = dataclasses.replace(GOOD_OBS, text=("prompt",))
    with pytest.raises(ServerSpecMismatchError, match="task/id"):
        check_server(GOOD_ACTIONS, no_task, EMULATED)


def test_a_sim_checkpoint_on_a_real_arm_needs_the_override() -> None:
    assert is_real_arm(REAL) and not is_real_arm(EMULATED)
    with pytest.raises(SimCheckpointRefusedError, match="--allow-sim-checkpoint"):
        check_server(GOOD_ACTIONS, GOOD_OBS, REAL)
    assert check_server(GOOD_ACTIONS, GOOD_OBS, REAL, allow_sim_checkpoint=True).horizon == 16
    real_trained = dataclasses.replace(GOOD_ACTIONS, trained_in="real")
    assert check_server(real_trained, GOOD_OBS, REAL).trained_in == "real"
    # The name alone does not make a profile emulated: on a real interface it is a real arm.
    renamed = dataclasses.replace(
        EMULATED, can=dataclasses.replace(EMULATED.can, interface="socketcan", channel="can0")
    )
    assert is_real_arm(renamed)
    with pytest.raises(SimCheckpointRefusedError):
        check_server(GOOD_ACTIONS, GOOD_OBS, renamed)
    # A mismatch is reported before the sim question.
    with pytest.raises(ServerSpecMismatchError):
        check_server(dataclasses.replace(GOOD_ACTIONS, zero_convention="old"), GOOD_OBS, REAL)


class _Policy:
    def __init__(self, action_spec: ActionSpec) -> None:
        self.action_spec = action_spec
        self.observation_spec = GOOD_OBS

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        return {"actions": np.zeros((self.action_spec.horizon, 7), np.float32)}

    def reset(self) -> None:
        pass


@pytest.fixture
def old_zero_server() -> Iterator[ServerThread]:
    policy = _Policy(dataclasses.replace(GOOD_ACTIONS, zero_convention="old"))
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as running:
        yield running


def test_the_check_runs_on_the_servers_metadata_at_connect(old_zero_server: ServerThread) -> None:
    link = ClientLink(old_zero_server.uri)
    try:
        with pytest.raises(ServerSpecMismatchError, match="zero_convention"):
            connect_checked(link, ServerChecker(EMULATED), Backoff(max_attempts=1))
    finally:
        link.close()


def test_no_server_is_a_typed_error_after_bounded_attempts() -> None:
    link = ClientLink("ws://127.0.0.1:9", connect_timeout_s=0.5)  # discard port: nothing there
    slept: list[float] = []
    with pytest.raises(LinkLostError, match="3 attempts"):
        connect_checked(link, ServerChecker(EMULATED), Backoff(initial_s=0.1, max_attempts=2),
                        sleep=slept.append)  # fmt: skip
    assert slept == [0.1, 0.2]


# --- cameras ------------------------------------------------------------------------------------


class _FakeCapture:
    def __init__(self, frames: list[np.ndarray], opened: bool = True) -> None:
        self.frames, self.opened = frames, opened
        self.props: dict[int, float] = {}
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802
        return self.opened

    def read(self) -> tuple[bool, Any]:
        if not self.frames:
            return False, None
        return True, self.frames.pop(0)

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def release(self) -> None:
        self.released = True


def test_opencv_camera_keeps_the_profiles_eye_of_a_side_by_side_frame() -> None:
    import cv2

    zed = load_camera_profile("zed2")
    frame = np.zeros((720, 2560, 3), np.uint8)
    frame[:, :1280] = (10, 20, 30)  # left eye, BGR
    frame[:, 1280:] = (200, 200, 200)
    capture = _FakeCapture([frame, np.zeros((480, 640, 3), np.uint8)])
    camera = OpenCVCamera(zed, open_capture=lambda source: capture)
    assert capture.props[cv2.CAP_PROP_FRAME_WIDTH] == 2560
    assert capture.props[cv2.CAP_PROP_FPS] == 30.0
    rgb = camera.read()
    assert rgb.shape == (720, 1280, 3)
    assert tuple(rgb[0, 0]) == (30, 20, 10)  # RGB of the left eye
    with pytest.raises(CameraError, match="frame is 640x480"):
        camera.read()  # not what the profile's device delivers
    with pytest.raises(CameraError, match="no frame"):
        camera.read()
    camera.close()
    assert capture.released
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(zed, open_capture=lambda source: _FakeCapture([], opened=False))


def test_real_cameras_give_the_policys_letterboxed_views() -> None:
    from cueflow_rt.grounding.transform import PolicyImageTransform

    rng = np.random.default_rng(0)
    tp_frame = rng.integers(0, 256, (720, 2560, 3), dtype=np.uint8)
    wr_frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    tp = OpenCVCamera(load_camera_profile("zed2"), open_capture=lambda s: _FakeCapture([tp_frame]))
    wr = OpenCVCamera(load_camera_profile("d435i"), open_capture=lambda s: _FakeCapture([wr_frame]))
    capture = RealCameras(tp, wr, 64).capture(0.0, full_frame=True)
    assert capture.views.shape == (2, 64, 64, 3) and capture.first_frame is not None
    left = np.ascontiguousarray(tp_frame[:, :1280, ::-1])
    np.testing.assert_array_equal(capture.first_frame, left)
    # The same letterbox as the policy's transform (which System 2 builds the cue through).
    for image in (left, np.ascontiguousarray(wr_frame[:, :, ::-1])):
        want = PolicyImageTransform(image.shape[1], image.shape[0], 64, 64, 4).apply(image)
        np.testing.assert_array_equal(letterbox(image, 64), want)
    np.testing.assert_array_equal(capture.views[0], letterbox(left, 64))
