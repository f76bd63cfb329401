"""The workstation's policy behind the real server: System 2 once per task, steered chunks after.

The base and the adapter are small randomly initialized models built here (no checkpoint, no
hub); the scene is rendered by the simulator; System 2 is the offline backend.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.grounding.system2 import CueReady, ground_instruction
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.runtime.client import PolicyClient, ServerError
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer.predictor import ChunkPredictor

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def scene_frame() -> tuple[Any, np.ndarray]:
    scene = build_scene(Setting.III, 4, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0)
    )
    return scene, frame.rgb


@pytest.fixture(scope="module")
def server() -> Iterator[ServerThread]:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    predictor = ChunkPredictor(CueflowVLA(BaseConfig()), seed=0)
    policy = CueSteeredPolicy(predictor, OfflineBackend(), max_tasks=2)
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as running:
        yield running


def policy_images(config: BaseConfig, frame: np.ndarray) -> np.ndarray:
    view = config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    return np.stack([view, view]).astype(np.uint8)  # the wrist view stands in: same shape


def request(frame: np.ndarray, instruction: str, task: str, first: bool) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "observation/images": policy_images(BaseConfig(), frame),
        "observation/state": np.zeros(7, np.float32),
        "prompt": instruction,
        "task/id": task,
    }
    if first:
        obs["task/first_frame"] = frame
    return obs


def test_grounds_once_then_serves_steered_chunks(
    server: ServerThread, scene_frame: tuple[Any, np.ndarray]
) -> None:
    scene, frame = scene_frame
    instruction = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    client = PolicyClient(server.uri)
    assert client.action_spec.horizon == BaseConfig().horizon
    first = client.infer(request(frame, instruction, "t1", first=True))
    assert first["actions"].shape == (16, 7) and np.isfinite(first["actions"]).all()
    assert first["grounding"]["status"] == "ready"
    # The cue in the reply is System 2's, built through the policy's own image transform.
    expected = ground_instruction(
        frame, instruction, OfflineBackend(), BaseConfig().image_transform(1280, 720)
    )
    assert isinstance(expected, CueReady)
    np.testing.assert_array_equal(first["cue"], expected.cue)
    assert first["grounding"]["prompt"] == expected.prompt
    later = client.infer(request(frame, instruction, "t1", first=False))
    np.testing.assert_array_equal(later["cue"], first["cue"])
    done = client.infer({**request(frame, instruction, "t1", first=False), "task/done": True})
    assert not done["cue"].any()  # the zero cue ends the task
    client.close()


def test_ungroundable_instruction_gets_no_actions_and_a_reason(
    server: ServerThread, scene_frame: tuple[Any, np.ndarray]
) -> None:
    _, frame = scene_frame
    client = PolicyClient(server.uri)
    for instruction, status in (
        ("the bag with order number 8", "not_found"),
        ("put it in the box", "unparsed"),
    ):
        reply = client.infer(request(frame, instruction, "t2", first=True))
        assert reply["actions"].shape == (0, 7)
        assert reply["grounding"]["status"] == status and reply["grounding"]["reason"]
    client.close()


def test_a_task_without_grounding_is_refused(server: ServerThread) -> None:
    client = PolicyClient(server.uri)
    frame = np.zeros((720, 1280, 3), np.uint8)
    with pytest.raises(ServerError, match="no grounding yet"):
        client.infer(request(frame, "give me the red bag", "never-grounded", first=False))


def test_tasks_are_bounded(server: ServerThread, scene_frame: tuple[Any, np.ndarray]) -> None:
    scene, frame = scene_frame
    instruction = f"order {scene.target_bag.spec.tag_value} please"
    client = PolicyClient(server.uri)
    for task in ("a", "b", "c"):  # max_tasks=2: "a" is forgotten
        client.infer(request(frame, instruction, task, first=True))
    client.infer(request(frame, instruction, "c", first=False))
    with pytest.raises(ServerError, match="no grounding yet"):
        client.infer(request(frame, instruction, "a", first=False))


def test_serve_command_serves_saved_checkpoints(tmp_path: Any) -> None:
    """`cueflow serve` in its own process, on checkpoints saved here; a client gets a chunk."""
    import socket
    import subprocess
    import sys
    import time

    from cueflow_rt.policy.checkpoint import save_base

    torch.manual_seed(1)
    save_base(tmp_path / "base", CueflowVLA(BaseConfig()))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cueflow_rt.cli",
            "serve",
            "--base",
            str(tmp_path / "base"),
            "--port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        client = None
        for _ in range(100):  # the server imports torch first: wait for it, bounded
            try:
                client = PolicyClient(f"ws://127.0.0.1:{port}", retries=0, connect_timeout_s=1)
                break
            except Exception:
                time.sleep(0.2)
        assert client is not None, "the server did not come up"
        frame = np.zeros((720, 1280, 3), np.uint8)
        reply = client.infer(request(frame, "give me the red bag", "t", first=True))
        assert reply["grounding"]["status"] == "not_found"  # an empty table: nothing to ground
        client.close()
    finally:
        process.terminate()
        process.wait(timeout=10)
