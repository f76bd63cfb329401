"""Our demonstrations through LeRobot's own training tool and back (run in .venv-lerobot): a
corpus exported with ``cueflow export-lerobot``, a tiny SmolVLA trained on it by
``lerobot-train`` (a few steps, offline, the VLM directory written here), that checkpoint
loaded by the project: its chunk equals ``predict_action_chunk`` through the checkpoint's own
saved processors, and ``cueflow train adapter --base lerobot:CKPT --dataset lerobot:EXPORT``
trains an adapter that then steers it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)
os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np
import tiny_smolvla as tiny
import torch
from export_corpus import CAMERAS
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from test_real_smolvla import processors

from cueflow_rt.cli import main
from cueflow_rt.policy.lerobot_base import LeRobotBase
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.policy.sampling import sample_actions
from cueflow_rt.steer.adapter import load_adapter
from cueflow_rt.steer.predictor import ChunkPredictor

pytestmark = pytest.mark.slow
CHUNK = 4


@pytest.fixture(scope="module")
def trained(exported: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The checkpoint lerobot-train writes after 4 steps on the export."""
    root = tmp_path_factory.mktemp("lerobot_train")
    vlm = tiny.write_vlm(root / "vlm")
    out = root / "run"
    train = Path(sys.executable).with_name("lerobot-train")
    args = [
        "--dataset.repo_id=local/cueflow-test", f"--dataset.root={exported}",
        "--policy.type=smolvla", f"--policy.vlm_model_name={vlm}",
        "--policy.load_vlm_weights=false", "--policy.push_to_hub=false", "--policy.device=cpu",
        "--policy.num_vlm_layers=2", f"--policy.chunk_size={CHUNK}",
        f"--policy.n_action_steps={CHUNK}", "--policy.max_state_dim=8",
        "--policy.max_action_dim=8", "--policy.resize_imgs_with_padding=[32, 32]",
        "--policy.tokenizer_max_length=12", "--steps=4", "--batch_size=2", "--num_workers=0",
        "--save_freq=4", "--eval_freq=0", "--wandb.enable=false", "--seed=0",
        f"--output_dir={out}",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(train), *args], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "config.json").exists()
    return checkpoint


def test_the_trained_policy_takes_only_the_robots_inputs(trained: Path) -> None:
    """LeRobot makes every observation.* feature a policy input: the export's cue column is
    kept outside it, so the policy asks its robot for the cameras and the state alone."""
    config = json.loads((trained / "config.json").read_text())
    assert set(config["input_features"]) == {*CAMERAS, "observation.state"}


def test_the_trained_checkpoint_equals_lerobots_own_inference(trained: Path) -> None:
    predictor = ChunkPredictor.from_checkpoints(f"lerobot:{trained}", seed=0)
    base = predictor.base
    assert isinstance(base, LeRobotBase)
    assert base.config.camera_keys == CAMERAS and base.config.image_size == 64
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, 2, 3, 64, 64), generator=g, dtype=torch.uint8)
    state = torch.randn(1, 7, generator=g)
    noise = torch.randn(1, CHUNK, 8, generator=g)
    prompt = "give me the red bag"
    tokens, mask = base.tokenizer([prompt])
    obs = Observation(images, state, tokens, mask)
    ours = base.unnormalize_actions(sample_actions(base, base.encode_prefix(obs), noise))
    lerobot_policy = SmolVLAPolicy.from_pretrained(str(trained)).eval()
    pre, post = processors(trained)
    batch = {key: images[:, i].float() / 255.0 for i, key in enumerate(CAMERAS)}
    batch |= {"observation.state": state, "task": [prompt]}
    expected = post(lerobot_policy.predict_action_chunk(pre(batch), noise=noise.clone()))
    assert torch.equal(ours, expected), (ours - expected).abs().max()


def test_an_adapter_trains_on_the_export_and_steers_the_trained_policy(
    trained: Path, exported: Path, tmp_path: Path
) -> None:
    out = tmp_path / "adapter"
    argv = ["train", "adapter", "--base", f"lerobot:{trained}", "--dataset", f"lerobot:{exported}",
            "--out", str(out), "--steps", "3", "--batch-size", "4", "--warmup-steps", "1"]  # fmt: skip
    assert main(argv) == 0
    adapter = load_adapter(out)
    assert adapter.config.cue_grid == (16, 16)
    frozen = ChunkPredictor.from_checkpoints(f"lerobot:{trained}", seed=1)
    steered = ChunkPredictor.from_checkpoints(f"lerobot:{trained}", out, seed=1)
    views = np.random.default_rng(1).integers(0, 256, (2, 3, 64, 64), dtype=np.uint8)
    cue = np.zeros((16, 16), np.float32)
    cue[4, 9] = 1.0
    state = np.zeros(7, np.float32)
    a = frozen.predict(views, state, "give me the red bag")
    b = steered.predict(views, state, "give me the red bag", cue)
    assert a.shape == b.shape == (CHUNK, 7) and np.isfinite(b).all()
    steered.reset()
    zero = steered.predict(views, state, "give me the red bag", cue, strength=0.0)
    np.testing.assert_allclose(zero, a, atol=1e-6)
