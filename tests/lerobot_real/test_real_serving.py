"""A real SmolVLA (LeRobot 0.4.4, tiny and random, built offline) with an adapter, served by
``cueflow serve --base lerobot:DIR --adapter DIR`` in its own process on 127.0.0.1, asked by the
project's websocket client (run in .venv-lerobot). The reply's chunk is the one the same
predictor gives in this process, and the bridge's own check of the served specs passes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)

import numpy as np
import numpy.typing as npt
import tiny_smolvla as tiny
import torch

from cueflow_rt.bridge.server_check import check_server
from cueflow_rt.config import load_arm_profile
from cueflow_rt.policy.lerobot_base import LeRobotBase
from cueflow_rt.policy.lerobot_flow import load_lerobot_policy
from cueflow_rt.runtime.client import PolicyClient
from cueflow_rt.sim.scene import Scene
from cueflow_rt.steer.adapter import CueAdapter, save_adapter
from cueflow_rt.steer.config import AdapterConfig
from cueflow_rt.steer.predictor import ChunkPredictor

CUE_GRID = (8, 8)  # 4 px patches on the 32 px view
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("served")
    vlm = tiny.write_vlm(root / "vlm")
    tiny.save_smolvla(root / "policy", tiny.smolvla_config(vlm))
    spec = load_lerobot_policy(root / "policy").policy.spec
    torch.manual_seed(0)
    adapter = CueAdapter(AdapterConfig.for_policy(spec, CUE_GRID, "per_dim"))
    with torch.no_grad():
        for p in adapter.film.parameters():
            p.add_(0.05)  # a non-zero head, so the adapter moves the chunk
    save_adapter(root / "adapter", adapter)
    return root / "policy", root / "adapter"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def served(checkpoints: tuple[Path, Path]) -> Iterator[str]:
    policy, adapter = checkpoints
    port = free_port()
    command = [sys.executable, "-m", "cueflow_rt.cli", "serve", "--base", f"lerobot:{policy}"]
    command += ["--adapter", str(adapter), "--host", "127.0.0.1", "--port", str(port)]
    command += ["--seed", "0"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}
    process = subprocess.Popen(command, env=env, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_port(process, port)
        yield f"ws://127.0.0.1:{port}"
    finally:
        process.terminate()
        process.wait(timeout=30)


def wait_for_port(process: subprocess.Popen[str], port: int) -> None:
    """Until the server accepts (polled: the process prints no port); a server that exits
    fails the test with its stderr."""
    for _ in range(600):
        if process.poll() is not None:
            assert process.stderr is not None
            pytest.fail(f"cueflow serve exited {process.returncode}: {process.stderr.read()}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.2)
    pytest.fail("cueflow serve did not listen within 120 s")


def test_serve_a_real_smolvla_with_an_adapter(
    served: str,
    checkpoints: tuple[Path, Path],
    setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]],
) -> None:
    scene, frame = setting_iii_frame
    client = PolicyClient(served)
    spec = client.action_spec
    assert spec.horizon == tiny.CHUNK and spec.extras["cue_grid"] == list(CUE_GRID)
    assert spec.extras["image_size"] == tiny.SIDE and spec.extras["cameras"] == 2
    contract = check_server(spec, client.observation_spec, load_arm_profile("piper_emulated"))
    assert (contract.image_size, contract.horizon) == (tiny.SIDE, tiny.CHUNK)

    policy, adapter = checkpoints
    local = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=0)
    assert isinstance(local.base, LeRobotBase)
    view = local.base.config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    views = np.stack([view, view]).astype(np.uint8)
    state = np.zeros(7, np.float32)
    prompt = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    reply = client.infer(
        {
            "observation/images": views,
            "observation/state": state,
            "prompt": prompt,
            "task/id": "t1",
            "task/first_frame": frame,
        }
    )
    assert reply["grounding"]["status"] == "ready"
    cue = np.array(reply["cue"], np.float32)
    assert cue.shape == CUE_GRID and float(cue.max()) > 0
    actions = np.asarray(reply["actions"])
    assert actions.shape == (tiny.CHUNK, 7) and np.isfinite(actions).all()
    # The base is conditioned on grounding's standardized prompt; the wire's images are HWC.
    standardized = str(reply["grounding"]["prompt"])
    expected = local.predict(views, state, standardized, cue, layout="hwc")
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-5)
    client.close()


@pytest.mark.slow
def test_evaluate_a_real_smolvla_with_an_adapter(checkpoints: tuple[Path, Path]) -> None:
    """``cueflow eval``'s method builder on ``lerobot:DIR`` and an adapter: one simulator
    episode of 16 steps, two chunks of 8."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.eval.methods import MethodSpec, PolicyMethod, build_method
    from cueflow_rt.eval.rollout import run_episode
    from cueflow_rt.sim.record import RecordConfig, Recorder
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    policy, adapter = checkpoints
    method = build_method(MethodSpec("Ours", "policy", f"lerobot:{policy}", str(adapter)))
    assert isinstance(method, PolicyMethod) and isinstance(method.predictor.base, LeRobotBase)
    config = method.policy_config
    assert (config.image_size, config.cue_patch) == (tiny.SIDE, tiny.SIDE // CUE_GRID[0])
    recorder = Recorder(
        PiperKinematics.from_profile("piper"),
        load_arm_profile("piper"),
        RecordConfig(image_size=config.image_size, cue_patch=config.cue_patch),
    )
    scene = build_scene(Setting.II, 2, Viewpoint.TRAINING, CameraSetup.from_profiles())
    instruction = f"give me the {scene.target_bag.spec.descriptor.value} bag"
    result = run_episode(scene, method, recorder, instruction, max_steps=16)
    assert result.refusal is None and result.outcome is not None
    assert result.steps == 16 and result.chunks == 2
