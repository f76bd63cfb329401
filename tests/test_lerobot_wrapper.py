"""The LeRobot flow-policy wrapper (policy/lerobot_flow.py) in the project's venv, on the CPU
STAND-IN of SmolVLA (tests/lerobot_standin.py): LeRobot 0.4.4, the last release for Python
3.11, pins torch < 2.11 and transformers < 5, so it cannot live in the project's environment;
tests/lerobot_real/ runs the wrapper against the real package in .venv-lerobot.
The stand-in has LeRobot 0.4.4's call signatures, tensor shapes, dict KV cache and sampling
loop (time recomputed as 1 + k*dt each step, x_t = x_t + dt*v_t).

Checked: the model's own loop driven through the wrapper, and the runtime's integrators, equal
its ``sample_actions`` bit for bit; a zero-initialised adapter leaves the chunk bit for bit;
the feature is exactly what ``action_out_proj`` receives; pi0's and SmolVLA's image padding,
empty cameras, the normalization modes and the per-position flow time; and ``cueflow train
adapter --base lerobot:DIR --dataset lerobot:ROOT`` runs 3 steps on a LeRobot v3.0 dataset
(parquet + mp4) written here, changing only the adapter.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from lerobot_standin import StandinConfig, StandinSmolVLAPolicy

from cueflow_rt.policy.lerobot_flow import (
    InputConverter,
    LeRobotFlowPolicy,
    Normalizer,
    load_lerobot_policy,
)
from cueflow_rt.policy.protocol import FlowPolicy, Observation
from cueflow_rt.policy.sampling import sample_actions
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.steer.adapter import CueAdapter, load_adapter
from cueflow_rt.steer.config import AdapterConfig
from cueflow_rt.steer.sampling import SteeredSampler

CONFIG = StandinConfig()
B = 3
PROMPTS = ["pick up the red bag", "put the bag in the box please", "grab it"]


def stats(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state.mean": torch.randn(7, generator=g),
        "observation.state.std": torch.rand(7, generator=g) + 0.5,
        "action.mean": torch.randn(7, generator=g),
        "action.std": torch.rand(7, generator=g) + 0.5,
    }


@pytest.fixture(scope="module")
def standin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return StandinSmolVLAPolicy(CONFIG, stats()).save_pretrained(tmp_path_factory.mktemp("standin"))


@pytest.fixture(scope="module")
def policy(standin_dir: Path) -> LeRobotFlowPolicy:
    return load_lerobot_policy(standin_dir).policy


def observation(seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    # Not the model's resolution (32 x 32): the converter resizes with padding.
    images = torch.randint(0, 256, (B, 1, 3, 24, 40), generator=g, dtype=torch.uint8)
    tokens, mask = WordTokenizer(CONFIG.vocab, CONFIG.tokenizer_max_length)(PROMPTS)
    return Observation(images, torch.randn(B, 7, generator=g), tokens, mask)


def noise(seed: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, CONFIG.chunk_size, CONFIG.max_action_dim, generator=g)


def test_spec_and_protocol(policy: LeRobotFlowPolicy) -> None:
    assert isinstance(policy, FlowPolicy)
    s = policy.spec
    assert (s.horizon, s.action_dim, s.real_action_dim) == (8, 8, 7)
    assert (s.feature_dim, s.num_steps, s.time_convention) == (24, 10, "noise_at_1")


def lerobot_loop(policy: LeRobotFlowPolicy, prefix: Any, eps: torch.Tensor) -> torch.Tensor:
    """LeRobot 0.4.4's Euler loop (``modeling_smolvla.py``'s ``sample_actions``) driven through
    the wrapper's ``step``: ``dt = -1/N`` a Python float, the time recomputed as ``1 + k*dt``
    and sent as float32, ``x_t = x_t + dt * v_t``."""
    n = policy.spec.num_steps
    dt = -1.0 / n
    x = eps
    for k in range(n):
        time = torch.tensor(1.0 + k * dt, dtype=torch.float32).expand(x.shape[0])
        v, _ = policy.step(prefix, x, time)
        x = x + dt * v
    return x


def accumulated_times(n: int) -> list[float]:
    """The loop 0.4.4 does NOT run: float32 time from 1 accumulated by dt."""
    dt = torch.tensor(-1.0 / n, dtype=torch.float32)
    time, out = torch.tensor(1.0, dtype=torch.float32), []
    for _ in range(n):
        out.append(float(time))
        time = time + dt
    return out


def test_standin_loop_recomputes_its_time(policy: LeRobotFlowPolicy) -> None:
    model: Any = policy.model
    seen: list[torch.Tensor] = []
    original = model.denoise_step

    def spy(**kwargs: Any) -> torch.Tensor:  # 0.4.4 calls denoise_step with keywords only
        seen.append(kwargs["timestep"].clone())
        velocity: torch.Tensor = original(**kwargs)
        return velocity

    model.__dict__["denoise_step"] = spy
    try:
        policy.model_sample(observation(), noise())
    finally:
        del model.__dict__["denoise_step"]
    n = policy.spec.num_steps
    assert all(t.dtype == torch.float32 and t.shape == (B,) for t in seen)
    times = [float(t[0]) for t in seen]
    expected = [float(torch.tensor(1.0 + k * (-1.0 / n), dtype=torch.float32)) for k in range(n)]
    assert times == expected
    # The check can fail: accumulating float32 time gives other values at some steps.
    assert accumulated_times(n) != expected


def test_wrapped_sampling_equals_the_models_own(policy: LeRobotFlowPolicy) -> None:
    obs, eps = observation(), noise()
    reference = policy.model_sample(obs, eps)
    prefix = policy.encode_prefix(obs)
    # The wrapper's prefix and step are the model's: its own loop through them, bit for bit.
    assert torch.equal(lerobot_loop(policy, prefix, eps), reference)
    # The runtime's integrators (tau_k = 1 - k/N from integers: the same float32 times as
    # 1 + k*dt) give the model's chunk bit for bit.
    for integrator in ("rust", "torch"):
        chunk = sample_actions(policy, prefix, eps, integrator=integrator)
        assert torch.equal(chunk, reference), integrator
    assert torch.equal(eps, noise())  # no loop wrote the caller's noise
    assert (reference - eps).abs().max() > 0.1  # the flow moved the chunk

    # The check can fail: the same loop with the time reversed (t = 1 - tau) lands elsewhere.
    class Reversed(LeRobotFlowPolicy):
        def step(self, p: Any, x: torch.Tensor, tau: torch.Tensor) -> Any:
            return super().step(p, x, 1.0 - tau)

    wrong = Reversed(
        policy.model,
        horizon=8,
        action_dim=8,
        real_action_dim=7,
        num_steps=10,
        inputs=policy.inputs,
    )
    reversed_chunk = sample_actions(wrong, wrong.encode_prefix(obs), eps)
    assert (reversed_chunk - reference).abs().max() > 1e-3


def test_zero_initialised_adapter_leaves_the_chunk_bit_exact(policy: LeRobotFlowPolicy) -> None:
    obs, eps = observation(1), noise(6)
    cue = torch.rand(B, 8, 8, generator=torch.Generator().manual_seed(2))
    for form in ("per_dim", "per_position"):
        torch.manual_seed(0)
        adapter = CueAdapter(AdapterConfig.for_policy(policy.spec, (8, 8), form)).eval()
        for integrator in ("rust", "torch"):
            frozen = SteeredSampler(policy, None, integrator).sample(obs, None, eps)
            steered = SteeredSampler(policy, adapter, integrator).sample(obs, cue, eps)
            assert torch.equal(steered, frozen), (form, integrator)
    # The adapter's path is live: a non-zero head moves the chunk.
    with torch.no_grad():
        for p in adapter.film.parameters():
            p.add_(0.05)
    moved = SteeredSampler(policy, adapter, "torch").sample(obs, cue, eps)
    assert (moved - frozen).abs().max() > 1e-4


def test_feature_is_what_action_out_proj_receives(policy: LeRobotFlowPolicy) -> None:
    model: Any = policy.model
    obs = observation(2)
    x = noise(7)
    tau = torch.full((B,), 0.7)
    seen: list[torch.Tensor] = []
    handle = model.action_out_proj.register_forward_pre_hook(
        lambda _m, inputs: seen.append(inputs[0].detach().clone())
    )
    try:
        prefix = policy.encode_prefix(obs)
        velocity, feature = policy.step(prefix, x, tau)
    finally:
        handle.remove()
    assert len(seen) == 1 and torch.equal(feature, seen[0])
    assert feature.shape == (B, CONFIG.chunk_size, 24) and feature.dtype == torch.float32
    with torch.no_grad():
        assert torch.equal(model.action_out_proj(feature), velocity)
        # The same velocity by the model's own route: its prefix pass, then denoise_step.
        pad, cache = model._prefix_cache(*policy.inputs(obs))
        assert torch.equal(model.denoise_step(pad, cache, x, tau), velocity)
    # The prefix is immutable: another step gives the same bits, the cache is unchanged.
    cache = prefix.arguments["past_key_values"]
    before = {i: {k: t.clone() for k, t in layer.items()} for i, layer in cache.items()}
    again, feature_again = policy.step(prefix, x, tau)
    assert torch.equal(again, velocity) and torch.equal(feature_again, feature)
    assert all(torch.equal(cache[i][k], t) for i, layer in before.items() for k, t in layer.items())
    # tau (B, H): accepted when uniform over the chunk, refused otherwise.
    per_position, _ = policy.step(prefix, x, tau[:, None].expand(B, CONFIG.chunk_size))
    assert torch.equal(per_position, velocity)
    ramp = torch.linspace(0.2, 0.9, CONFIG.chunk_size).expand(B, -1)
    with pytest.raises(ValueError, match="one time per sample"):
        policy.step(prefix, x, ramp)


def test_normalizer_round_trip_and_padding() -> None:
    s = stats()
    actions = Normalizer("MEAN_STD", {"mean": s["action.mean"], "std": s["action.std"]}, 8)
    raw = torch.randn(2, 8, 7)
    normalized = actions.normalize(raw)
    assert normalized.shape == (2, 8, 8) and torch.equal(normalized[..., 7], torch.zeros(2, 8))
    torch.testing.assert_close(
        normalized[..., :7], (raw - s["action.mean"]) / (s["action.std"] + 1e-8)
    )
    torch.testing.assert_close(actions.unnormalize(normalized, 7), raw, atol=1e-5, rtol=0)
    q = Normalizer("QUANTILES", {"q01": torch.zeros(7), "q99": torch.full((7,), 4.0)}, 8)
    torch.testing.assert_close(q.normalize(torch.full((1, 7), 3.0))[0, :7], torch.full((7,), 0.5))
    with pytest.raises(ValueError, match="needs statistics"):
        Normalizer("QUANTILES", {"mean": torch.zeros(7)}, 8)
    converter = InputConverter(32, None)
    obs = observation()
    images, masks, _, _ = converter(obs)
    assert images[0].shape == (B, 3, 32, 32) and bool(masks[0].all())
    assert float(images[0].min()) >= -1.0 and float(images[0].max()) <= 1.0


# ---- cueflow train adapter on a LeRobot-format dataset ------------------------------------

FPS = 10
LENGTHS = (6, 5)
KEY = "observation.images.front"


def frame_value(global_frame: int) -> int:
    return 20 + 18 * global_frame  # a brightness ramp over the video file


def write_v3_dataset(root: Path) -> np.ndarray:
    """A two-episode LeRobot v3.0 dataset: one data parquet, one mp4 holding both episodes
    (from_timestamp 0 and 0.6 s), tasks/episodes parquet, stats.json; and the cue sidecar."""
    import cv2

    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    total = sum(LENGTHS)
    rng = np.random.default_rng(0)
    state = rng.normal(size=(total, 7)).astype(np.float32)
    action = rng.normal(size=(total, 7)).astype(np.float32)
    episode = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    frame = np.concatenate([np.arange(n) for n in LENGTHS])
    vec = pa.list_(pa.float32(), 7)
    data = pa.table(
        {
            "observation.state": pa.array(state.tolist(), type=vec),
            "action": pa.array(action.tolist(), type=vec),
            "timestamp": pa.array((frame / FPS).astype(np.float32)),
            "frame_index": pa.array(frame.astype(np.int64)),
            "episode_index": pa.array(episode.astype(np.int64)),
            "index": pa.array(np.arange(total, dtype=np.int64)),
            "task_index": pa.array(episode.astype(np.int64)),
        }
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(data, root / "data/chunk-000/file-000.parquet")
    video = root / f"videos/{KEY}/chunk-000/file-000.mp4"
    video.parent.mkdir(parents=True)
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (40, 24))
    for g in range(total):
        writer.write(np.full((24, 40, 3), frame_value(g), dtype=np.uint8))
    writer.release()
    starts = np.cumsum((0, *LENGTHS))
    tasks = ["pick up the red bag", "pick up the blue bag"]
    episodes = pa.table(
        {
            "episode_index": pa.array([0, 1], type=pa.int64()),
            "tasks": pa.array([[t] for t in tasks]),
            "length": pa.array(list(LENGTHS), type=pa.int64()),
            "dataset_from_index": pa.array(starts[:-1].tolist(), type=pa.int64()),
            "dataset_to_index": pa.array(starts[1:].tolist(), type=pa.int64()),
            "data/chunk_index": pa.array([0, 0], type=pa.int64()),
            "data/file_index": pa.array([0, 0], type=pa.int64()),
            f"videos/{KEY}/chunk_index": pa.array([0, 0], type=pa.int64()),
            f"videos/{KEY}/file_index": pa.array([0, 0], type=pa.int64()),
            f"videos/{KEY}/from_timestamp": pa.array((starts[:-1] / FPS).tolist()),
            f"videos/{KEY}/to_timestamp": pa.array((starts[1:] / FPS).tolist()),
        }
    )
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(episodes, root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(
        pa.table({"task_index": pa.array([0, 1], type=pa.int64()), "task": tasks}),
        root / "meta/tasks.parquet",
    )
    stats = {
        "observation.state": {"mean": state.mean(0).tolist(), "std": state.std(0).tolist()},
        "action": {"mean": action.mean(0).tolist(), "std": action.std(0).tolist()},
    }
    (root / "meta/stats.json").write_text(json.dumps(stats))
    vector = {"dtype": "float32", "shape": [7], "names": None}
    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "total_episodes": 2,
        "total_frames": total,
        "total_tasks": 2,
        "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "splits": {"train": "0:2"},
        "features": {
            "observation.state": vector,
            "action": vector,
            KEY: {"dtype": "video", "shape": [24, 40, 3], "names": ["height", "width", "channels"]},
            **{
                k: {"dtype": t, "shape": [1], "names": None}
                for k, t in [
                    ("timestamp", "float32"),
                    ("frame_index", "int64"),
                    ("episode_index", "int64"),
                    ("index", "int64"),
                    ("task_index", "int64"),
                ]
            },
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    cues = np.zeros((2, 8, 8), dtype=np.float32)
    cues[0, 2, 3] = cues[1, 6, 5] = 1.0
    np.save(root / "meta/cueflow_cues.npy", cues)
    return action


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_train_adapter_cli_on_a_lerobot_policy_and_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cueflow_rt.policy import lerobot_flow
    from cueflow_rt.policy.lerobot_dataset import LeRobotFormatDataset
    from cueflow_rt.steer.train import BASE_REF, train_adapter_main

    loaded: list[lerobot_flow.LoadedLeRobot] = []
    original = lerobot_flow.load_lerobot_policy

    def load_and_keep(*args: Any, **kwargs: Any) -> lerobot_flow.LoadedLeRobot:
        result = original(*args, **kwargs)
        loaded.append(result)
        return result

    monkeypatch.setattr(lerobot_flow, "load_lerobot_policy", load_and_keep)

    root = tmp_path / "dataset"
    action = write_v3_dataset(root)
    dataset = LeRobotFormatDataset(root, horizon=CONFIG.chunk_size)
    assert len(dataset) == sum(LENGTHS)
    sample = dataset[7]  # episode 1, frame 1: video frame 7 of the shared file
    assert sample["images"].shape == (1, 3, 24, 40) and sample["images"].dtype == np.uint8
    assert abs(float(sample["images"].mean()) - frame_value(7)) < 6  # mp4v is lossy
    assert sample["instruction"] == "pick up the blue bag" and sample["episode"] == 1
    # The chunk stops at the episode's end (frames 7..10, then the last one repeated).
    np.testing.assert_array_equal(sample["actions"], action[[7, 8, 9, 10, 10, 10, 10, 10]])
    assert sample["cue"][6, 5] == 1.0

    torch.manual_seed(0)
    # No saved normalizer: the statistics come from the dataset's meta/stats.json.
    base = StandinSmolVLAPolicy(replace(CONFIG, camera_keys=(KEY,))).save_pretrained(
        tmp_path / "base"
    )
    before = sha256(base / "model.safetensors")
    out = tmp_path / "adapter"
    argv = [
        "--base",
        f"lerobot:{base}",
        "--dataset",
        f"lerobot:{root}",
        "--out",
        str(out),
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--warmup-steps",
        "1",
        "--lr",
        "1e-2",
        "--generic-prompt",
        "pick up the bag",
        "--visual-mask-prob",
        "0.3",
    ]
    assert train_adapter_main(argv) == 0
    assert sha256(base / "model.safetensors") == before  # the base is untouched
    assert json.loads((out / BASE_REF).read_text())["sha256"] == before
    # The in-memory base the run trained against is still the checkpoint's.
    (used,) = loaded
    reloaded = StandinSmolVLAPolicy.from_pretrained(base).model.state_dict()
    for name, tensor in used.policy.model.state_dict().items():
        assert torch.equal(tensor.cpu(), reloaded[name]), name
    assert not any(p.requires_grad for p in used.policy.model.parameters())
    trained = load_adapter(out)
    torch.manual_seed(0)
    fresh = CueAdapter(trained.config)
    changed = [
        name
        for (name, p), (_, q) in zip(
            trained.state_dict().items(), fresh.state_dict().items(), strict=True
        )
        if not torch.equal(p, q)
    ]
    assert any(name.startswith("film.") for name in changed), changed
    assert trained.config.feature_dim == 24 and trained.config.action_dim == 8


def test_the_shipped_loader_knows_no_stand_in(tmp_path: Path) -> None:
    """The stand-in loads only because the tests register it; the package has no path to it,
    and LeRobot's own types cannot be taken over by a registered builder."""
    import importlib.util

    from cueflow_rt.policy import lerobot_flow
    from cueflow_rt.policy.errors import CheckpointKindError

    assert importlib.util.find_spec("cueflow_rt.policy.lerobot_standin") is None
    directory = StandinSmolVLAPolicy(CONFIG, stats()).save_pretrained(tmp_path / "p")
    builders = dict(lerobot_flow._BUILDERS)
    lerobot_flow._BUILDERS.clear()
    try:
        with pytest.raises(CheckpointKindError, match="supported are smolvla and pi0"):
            load_lerobot_policy(directory)
    finally:
        lerobot_flow._BUILDERS.update(builders)
    with pytest.raises(CheckpointKindError, match="LeRobot's own"):
        lerobot_flow.register_policy_builder(
            "smolvla", lerobot_flow._BUILDERS["cueflow_standin_smolvla"]
        )
