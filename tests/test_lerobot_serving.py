"""A LeRobot policy served, evaluated and steered through the same loader as the built-in base
(``ChunkPredictor.from_checkpoints``: ``lerobot:DIR`` or a LeRobot directory), on the CPU
stand-in of SmolVLA (tests/lerobot_standin.py) with two cameras, saved here with its
normalizer statistics, and an adapter saved here; the server is the real websocket server on
127.0.0.1, the episode the simulator's.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
import torch
from lerobot_standin import StandinConfig, StandinSmolVLAPolicy

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.server_check import check_server
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.methods import MethodSpec, PolicyMethod, build_method
from cueflow_rt.eval.rollout import run_episode
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.policy.checkpoint import base_checkpoint_kind, save_base
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.errors import CheckpointKindError
from cueflow_rt.policy.lerobot_base import LeRobotBase
from cueflow_rt.policy.lerobot_flow import load_lerobot_policy
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.runtime.action_check import ActionSpecMismatchError
from cueflow_rt.runtime.client import PolicyClient
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.sim.record import RecordConfig, Recorder
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer.adapter import CueAdapter, save_adapter
from cueflow_rt.steer.config import AdapterConfig
from cueflow_rt.steer.predictor import ChunkPredictor

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
torch.set_num_threads(1)

CAMERAS = ("observation.images.front", "observation.images.wrist")
CONFIG = StandinConfig(camera_keys=CAMERAS)  # 32 px views, chunk 8, actions padded 7 -> 8
CUE_GRID = (8, 8)  # 4 px patches on the 32 px view
UNNORMALIZED = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"}


def stats() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        "observation.state.mean": torch.randn(7, generator=g) * 0.1,
        "observation.state.std": torch.rand(7, generator=g) + 0.5,
        "action.mean": torch.randn(7, generator=g) * 0.1,
        "action.std": torch.rand(7, generator=g) * 0.2 + 0.1,
    }


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(LeRobot policy directory, adapter directory); the adapter's head is non-zero, so it
    moves the chunk."""
    root = tmp_path_factory.mktemp("lerobot_serving")
    torch.manual_seed(0)
    policy = StandinSmolVLAPolicy(CONFIG, stats()).save_pretrained(root / "policy")
    spec = load_lerobot_policy(policy).policy.spec
    adapter = CueAdapter(AdapterConfig.for_policy(spec, CUE_GRID, "per_dim"))
    with torch.no_grad():
        for p in adapter.film.parameters():
            p.add_(0.05)
    save_adapter(root / "adapter", adapter)
    return policy, root / "adapter"


def views(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (2, 3, 32, 32), dtype=np.uint8)


def test_the_loader_dispatches_on_the_checkpoint_kind(
    checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    policy, adapter = checkpoints
    assert base_checkpoint_kind(f"lerobot:{policy}") == ("lerobot", policy)
    assert base_checkpoint_kind(policy) == ("lerobot", policy)  # LeRobot's config.json says so
    builtin = save_base(tmp_path / "builtin", CueflowVLA(tiny_base_config()))
    assert base_checkpoint_kind(builtin) == ("cueflow_base", builtin)
    assert isinstance(ChunkPredictor.from_checkpoints(builtin).base, CueflowVLA)
    for reference in (f"lerobot:{policy}", str(policy)):
        predictor = ChunkPredictor.from_checkpoints(reference, adapter)
        assert isinstance(predictor.base, LeRobotBase)
        c = predictor.base.config
        assert (c.camera_keys, c.image_size, c.cue_grid) == (CAMERAS, 32, CUE_GRID)
        assert (c.action_dim, predictor.base.spec.action_dim, c.horizon) == (7, 8, 8)
    # Neither kind: a typed error naming the file and the kinds a base can be.
    (tmp_path / "empty").mkdir()
    cases = [
        (adapter, "'cueflow_adapter' config"),
        (tmp_path / "empty", "not readable"),
        (f"lerobot:{builtin}", "not a LeRobot policy config"),
    ]
    for reference, reason in cases:
        with pytest.raises(CheckpointKindError, match=reason) as error:
            ChunkPredictor.from_checkpoints(reference)
        message = str(error.value)
        assert "config.json" in message
        if reason != "not a LeRobot policy config":
            assert "'cueflow_base'" in message and "LeRobot" in message


def test_an_unsteered_chunk_is_the_models_own_in_raw_units(checkpoints: tuple[Path, Path]) -> None:
    policy, _ = checkpoints
    predictor = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", seed=3)
    state = np.linspace(-0.5, 0.5, 7, dtype=np.float32)
    chunk = predictor.predict(views(), state, "pick up the red bag")
    assert chunk.shape == (8, 7) and chunk.dtype == np.float32
    # The same chunk by hand: the model's own sample_actions from the predictor's first noise,
    # un-padded and un-normalized with the saved statistics.
    base = predictor.base
    assert isinstance(base, LeRobotBase)
    tokens, mask = base.tokenizer(["pick up the red bag"])
    obs = Observation(torch.as_tensor(views())[None], torch.as_tensor(state)[None], tokens, mask)
    noise = torch.randn(1, 8, 8, generator=torch.Generator().manual_seed(3))
    own = base.flow.model_sample(obs, noise)[0, :, :7]
    s = stats()
    np.testing.assert_array_equal(chunk, (own * s["action.std"] + s["action.mean"]).numpy())
    predictor.reset()
    np.testing.assert_array_equal(predictor.predict(views(), state, "pick up the red bag"), chunk)


def test_the_adapter_steers_a_lerobot_base(checkpoints: tuple[Path, Path]) -> None:
    policy, adapter = checkpoints
    frozen = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", seed=1)
    steered = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=1)
    cue = np.zeros(CUE_GRID, np.float32)
    cue[2, 5] = 1.0
    state = np.zeros(7, np.float32)
    a = frozen.predict(views(1), state, "pick up the bag")
    b = steered.predict(views(1), state, "pick up the bag", cue)
    assert np.isfinite(b).all() and np.abs(a - b).max() > 1e-4
    # Strength 0 is the frozen base again.
    steered.reset()
    np.testing.assert_allclose(
        steered.predict(views(1), state, "pick up the bag", cue, strength=0.0), a, atol=1e-6
    )


def test_several_draws_per_chunk_on_a_lerobot_base(checkpoints: tuple[Path, Path]) -> None:
    """Its prefix does not broadcast: the observation is encoded as repeated rows, and the chunk
    is still the mean of the draws, each sampled alone."""
    policy, adapter = checkpoints
    many = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=1, samples=3)
    one = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=1)
    cue = np.zeros(CUE_GRID, np.float32)
    cue[2, 5] = 1.0
    args = (views(1), np.zeros(7, np.float32), "pick up the bag", cue)
    for _ in range(2):  # the second chunk takes the path the first one found
        chunk = many.predict(*args)
    many.reset()
    many.next_noise()
    noise = many.next_noise()
    obs, cue_t = one.model_inputs(*args)
    draws = [one.to_raw(one.sampler.sample(obs, cue_t, noise[i : i + 1], one.num_steps),
                        obs.state) for i in range(3)]  # fmt: skip
    np.testing.assert_allclose(chunk, np.mean(draws, axis=0), atol=1e-5)


def test_real_time_chunking_on_a_lerobot_base(checkpoints: tuple[Path, Path]) -> None:
    """The leftover comes in the robot's 7 dims and is normalized and padded to the model's 8;
    guidance pulls the frozen steps towards it."""
    from cueflow_rt.steer.rtc_predict import predict_rtc

    policy, adapter = checkpoints
    predictor = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=2)
    cue = np.zeros(CUE_GRID, np.float32)
    state = np.zeros(7, np.float32)
    free = predictor.predict(views(2), state, "pick up the bag", cue)
    leftover = free[::-1].copy()  # a plan the free chunk does not follow
    predictor.reset()
    guided = predict_rtc(predictor, views(2), state, "pick up the bag", cue, leftover, 2, 4)
    assert guided.shape == (8, 7) and np.isfinite(guided).all()
    before = np.abs(free[:2] - leftover[:2]).mean()
    assert np.abs(guided[:2] - leftover[:2]).mean() < 0.5 * before


@pytest.fixture()
def server(checkpoints: tuple[Path, Path]) -> Iterator[tuple[ServerThread, ChunkPredictor]]:
    policy, adapter = checkpoints
    predictor = ChunkPredictor.from_checkpoints(f"lerobot:{policy}", adapter, seed=0)
    served = CueSteeredPolicy(predictor, OfflineBackend())
    with ServerThread(PolicyServer(served, ServerConfig(port=0))) as running:
        yield running, predictor


def test_serving_a_steered_lerobot_policy(
    server: tuple[ServerThread, ChunkPredictor],
    setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]],
) -> None:
    scene, frame = setting_iii_frame
    running, predictor = server
    client = PolicyClient(running.uri)
    spec = client.action_spec
    assert spec.horizon == 8 and spec.extras["cue_grid"] == list(CUE_GRID)
    assert spec.extras["image_size"] == 32 and spec.extras["cameras"] == 2
    # The policy's view of the frame, through the served base's own transform.
    view = predictor.base.config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    obs = {
        "observation/images": np.stack([view, view]).astype(np.uint8),
        "observation/state": np.zeros(7, np.float32),
        "prompt": f"Give me the bag with order number {scene.target_bag.spec.tag_value}",
        "task/id": "t1",
        "task/first_frame": frame,
    }
    # The bridge's own check of the served specs passes for the emulated PiPER.
    contract = check_server(spec, client.observation_spec, load_arm_profile("piper_emulated"))
    assert (contract.image_size, contract.horizon) == (32, 8)
    reply = client.infer(obs)
    assert reply["grounding"]["status"] == "ready"
    assert reply["actions"].shape == (8, 7) and np.isfinite(reply["actions"]).all()
    assert reply["cue"].shape == CUE_GRID and float(reply["cue"].max()) > 0


def test_a_base_of_other_action_dims_is_not_served_as_piper(tmp_path: Path) -> None:
    torch.manual_seed(0)
    six = StandinConfig(camera_keys=CAMERAS, action_dim=6, normalization_mapping=UNNORMALIZED)
    policy = StandinSmolVLAPolicy(six).save_pretrained(tmp_path / "six")
    predictor = ChunkPredictor.from_checkpoints(f"lerobot:{policy}")
    assert predictor.predict(views(), np.zeros(7, np.float32), "pick").shape == (8, 6)
    with pytest.raises(ActionSpecMismatchError, match="acts in 6 dims"):
        CueSteeredPolicy(predictor, OfflineBackend())


@pytest.mark.slow
def test_evaluating_a_lerobot_policy_through_the_eval_loader(
    checkpoints: tuple[Path, Path],
) -> None:
    policy, adapter = checkpoints
    method = build_method(MethodSpec("Ours", "policy", f"lerobot:{policy}", str(adapter)))
    assert isinstance(method, PolicyMethod) and isinstance(method.predictor.base, LeRobotBase)
    config = method.policy_config
    recorder = Recorder(
        PiperKinematics.from_profile("piper"),
        load_arm_profile("piper"),
        RecordConfig(image_size=config.image_size, cue_patch=config.cue_patch),
    )
    scene = build_scene(Setting.II, 2, Viewpoint.TRAINING, CameraSetup.from_profiles())
    instruction = f"give me the {scene.target_bag.spec.descriptor.value} bag"
    result = run_episode(scene, method, recorder, instruction, max_steps=16)
    assert result.refusal is None and result.outcome is not None
    assert result.steps == 16 and result.chunks == 2  # 8 actions a chunk


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_the_demo_runs_on_a_lerobot_base(tmp_path: Path) -> None:
    """``cueflow demo --base lerobot:DIR``: a short episode on the emulated arm, the stand-in's
    action statistics at the demo scene's waiting pose so its random chunks stay near it."""
    import uuid

    from cueflow_rt.demo.cli import DEFAULT_SEED, DemoOptions, run_demo

    scene = build_scene(Setting.III, DEFAULT_SEED, Viewpoint.TRAINING, CameraSetup.from_profiles())
    q = torch.tensor([*scene.world.arm.q, 0.03], dtype=torch.float32)
    demo_stats = {
        "observation.state.mean": q,
        "observation.state.std": torch.full((7,), 0.5),
        "action.mean": q.clone(),
        "action.std": torch.tensor([0.05] * 6 + [0.005]),
    }
    torch.manual_seed(0)
    policy = StandinSmolVLAPolicy(CONFIG, demo_stats).save_pretrained(tmp_path / "policy")
    spec = load_lerobot_policy(policy).policy.spec
    save_adapter(tmp_path / "adapter", CueAdapter(AdapterConfig.for_policy(spec, CUE_GRID)))
    options = DemoOptions(
        base=Path(f"lerobot:{policy}"),
        adapter=tmp_path / "adapter",
        out=tmp_path / "run",
        time_limit_s=2.0,
        channel=f"demo_lerobot_{uuid.uuid4().hex[:8]}",
        feedback_timeout_s=2.0,
        request_timeout_s=5.0,
        first_request_timeout_s=120.0,
        video=False,
    )
    result = run_demo(options)
    assert result.error is None, result.error
    assert result.grounding is not None and result.grounding["status"] == "ready"
    accepted, stale = result.timing["chunks_accepted"], result.timing["stale_steps_dropped"]
    assert isinstance(accepted, int) and isinstance(stale, int)
    assert accepted > 0 or stale >= CONFIG.chunk_size
