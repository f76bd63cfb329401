"""``cueflow_rt.policy.lerobot_flow`` against real LeRobot 0.4.4 (run in .venv-lerobot:
``.venv-lerobot/bin/python -m pytest tests/lerobot_real``): a tiny random SmolVLA built offline
(tiny_smolvla.py), loaded by the project's loader from its pretrained directory.

Checked: the wrapped chunk through both of the runtime's integrators against the model's own
``sample_actions`` and against ``SmolVLAPolicy.predict_action_chunk`` fed by LeRobot's own saved
pre- and post-processors; the KV cache each step receives; cameras matched by the policy's
``image_features`` keys (a swap changes the chunk, so feeding them by position would be seen);
``empty_cameras``; every normalization mode 0.4.4 has, QUANTILE10 included, against its
normalizer; the tokenizer's prompts against its tokenizer step."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)

import tiny_smolvla as tiny
import torch
from lerobot.configs.types import NormalizationMode
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.processor.pipeline import PolicyProcessorPipeline

from cueflow_rt.policy.errors import CameraKeyError, FlowTimeError
from cueflow_rt.policy.lerobot_flow import (
    LoadedLeRobot,
    load_lerobot_policy,
    match_cameras,
)
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.policy.sampling import sample_actions

torch.set_num_threads(1)
B = 2
# Of different lengths (SmolVLA pads to the longest), one already ending in the newline.
PROMPTS = ["pick up the red bag", "give me the blue cube on the left\n"]


@pytest.fixture(scope="session")
def vlm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny.write_vlm(tmp_path_factory.mktemp("vlm"))


@pytest.fixture(scope="module")
def policy_dir(vlm: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("smolvla")
    tiny.save_smolvla(directory, tiny.smolvla_config(vlm))
    return directory


@pytest.fixture(scope="module")
def loaded(policy_dir: Path) -> LoadedLeRobot:
    return load_lerobot_policy(policy_dir)


@pytest.fixture(scope="module")
def lerobot_policy(policy_dir: Path) -> SmolVLAPolicy:
    return SmolVLAPolicy.from_pretrained(str(policy_dir)).eval()


def camera_images(seed: int = 0, shape: tuple[int, int] = (24, 40)) -> dict[str, torch.Tensor]:
    """uint8 (B, 3, h, w) per camera key; not the model's resolution, so both resize."""
    g = torch.Generator().manual_seed(seed)
    return {
        key: torch.randint(0, 256, (B, 3, *shape), generator=g, dtype=torch.uint8)
        for key in tiny.CAMERAS
    }


def raw_state(seed: int = 0) -> torch.Tensor:
    return torch.randn(B, tiny.STATE_DIM, generator=torch.Generator().manual_seed(seed + 10))


def noise(seed: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, tiny.CHUNK, tiny.PADDED_DIM, generator=g)


def observation(loaded: LoadedLeRobot, images: dict[str, torch.Tensor]) -> Observation:
    """The project's observation: cameras stacked in the order of the loader's camera keys."""
    stacked = torch.stack([images[key] for key in loaded.camera_keys], dim=1)
    tokens, mask = loaded.tokenizer(PROMPTS)
    return Observation(stacked, raw_state(), tokens, mask)


def lerobot_batch(images: dict[str, torch.Tensor]) -> dict[str, Any]:
    """A raw observation as LeRobot's pre-processor takes it: float images in [0, 1]."""
    batch: dict[str, Any] = {k: v.to(torch.float32) / 255.0 for k, v in images.items()}
    batch["observation.state"] = raw_state()
    batch["task"] = list(PROMPTS)
    return batch


def processors(directory: Path) -> tuple[Any, Any]:
    """LeRobot's pre- and post-processor as saved in the policy directory."""
    pre = PolicyProcessorPipeline.from_pretrained(str(directory), "policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(
        str(directory),
        "policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post


def test_the_loader_reads_the_real_checkpoint(loaded: LoadedLeRobot, lerobot_policy: Any) -> None:
    s = loaded.policy.spec
    assert (s.horizon, s.action_dim, s.real_action_dim, s.num_steps) == (8, 8, 7, tiny.STEPS)
    assert loaded.camera_keys == tuple(lerobot_policy.config.image_features)
    assert s.feature_dim == lerobot_policy.model.action_out_proj.in_features
    # The same weights as LeRobot's own loader gives.
    ours = loaded.policy.model.state_dict()
    for name, value in lerobot_policy.model.state_dict().items():
        assert torch.equal(ours[name], value), name


def test_chunk_equals_sample_actions_through_both_integrators(loaded: LoadedLeRobot) -> None:
    policy = loaded.policy
    obs, eps = observation(loaded, camera_images()), noise()
    reference = policy.model_sample(obs, eps)  # SmolVLA's own loop
    prefix = policy.encode_prefix(obs)
    for integrator in ("rust", "torch"):
        chunk = sample_actions(policy, prefix, eps, integrator=integrator)
        assert torch.equal(chunk, reference), (integrator, (chunk - reference).abs().max())
    assert (reference - eps).abs().max() > 0.1  # the flow moved the chunk


@pytest.mark.parametrize("mode", ["MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10", "IDENTITY"])
def test_chunk_equals_predict_action_chunk_with_lerobots_processors(
    mode: str, vlm: Path, tmp_path: Path
) -> None:
    """LeRobot's whole path: its saved pre-processor (newline, tokenizer, normalizer), the
    policy's prepare_images/prepare_state, predict_action_chunk, its post-processor; the state
    and the actions normalized in each mode 0.4.4 has."""
    modes = {"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode}
    normalization = {k: NormalizationMode(v) for k, v in modes.items()}
    tiny.save_smolvla(tmp_path, tiny.smolvla_config(vlm, normalization_mapping=normalization))
    loaded = load_lerobot_policy(tmp_path)
    lerobot_policy = SmolVLAPolicy.from_pretrained(str(tmp_path)).eval()
    images, eps = camera_images(1), noise(6)
    pre, post = processors(tmp_path)
    batch = pre(lerobot_batch(images))
    expected = post(lerobot_policy.predict_action_chunk(batch, noise=eps.clone()))
    policy = loaded.policy
    obs = observation(loaded, images)
    assert torch.equal(obs.tokens, batch["observation.language.tokens"])
    assert torch.equal(obs.token_mask, batch["observation.language.attention_mask"].bool())
    for integrator in ("rust", "torch"):
        chunk = sample_actions(policy, policy.encode_prefix(obs), eps, integrator=integrator)
        actions = policy.unnormalize_actions(chunk)
        assert actions.shape == expected.shape == (B, tiny.CHUNK, tiny.ACTION_DIM)
        assert torch.equal(actions, expected), (integrator, (actions - expected).abs().max())


def test_every_step_sees_the_prefix_cache_unchanged(loaded: LoadedLeRobot) -> None:
    policy = loaded.policy
    obs = observation(loaded, camera_images(2))
    prefix = policy.encode_prefix(obs)
    cache = prefix.arguments["past_key_values"]

    def snapshot() -> list[torch.Tensor]:
        return [t.clone() for layer in cache.values() for t in layer.values()]

    before = snapshot()
    x, tau = noise(7), torch.full((B,), 0.6)
    first, _ = policy.step(prefix, x, tau)
    policy.step(prefix, noise(8), torch.full((B,), 0.2))  # another step between
    again, _ = policy.step(prefix, x, tau)
    assert torch.equal(first, again)
    assert all(torch.equal(a, b) for a, b in zip(before, snapshot(), strict=True))
    # A second observation's prefix is its own: the first one's steps are unchanged by it.
    other = policy.encode_prefix(observation(loaded, camera_images(3)))
    assert not torch.equal(policy.step(other, x, tau)[0], first)
    assert torch.equal(policy.step(prefix, x, tau)[0], first)


def test_cameras_go_by_image_features_key(loaded: LoadedLeRobot, lerobot_policy: Any) -> None:
    images, eps = camera_images(4), noise(9)
    batch = {k: v.to(torch.float32) / 255.0 for k, v in images.items()}
    batch["observation.state"] = loaded.policy.inputs(observation(loaded, images))[4]
    tokens, mask = loaded.tokenizer(PROMPTS)
    batch["observation.language.tokens"] = tokens
    batch["observation.language.attention_mask"] = mask
    # A dict given in the other order: LeRobot goes by image_features, so must the caller.
    reordered = dict(reversed(list(batch.items())))
    expected = lerobot_policy.model.sample_actions(
        *lerobot_policy.prepare_images(reordered),
        tokens,
        mask,
        batch["observation.state"],
        noise=eps.clone(),
    )
    policy = loaded.policy
    ours = policy.model_sample(observation(loaded, images), eps)
    assert torch.equal(ours, expected)
    # Swapped cameras give another prefix and chunk, where the right order is bit-exact: a
    # mapping by position would be caught here.
    swapped = dict(zip(tiny.CAMERAS, reversed(list(images.values())), strict=True))
    assert (policy.model_sample(observation(loaded, swapped), eps) - expected).abs().max() > 1e-5
    right = policy.encode_prefix(observation(loaded, images)).arguments["past_key_values"]
    wrong = policy.encode_prefix(observation(loaded, swapped)).arguments["past_key_values"]
    gap = (right[0]["key_states"] - wrong[0]["key_states"]).abs().max()
    assert gap > 1e-2
    # A dataset's cameras are matched by key, whatever their order, and must be the policy's.
    assert match_cameras(loaded.camera_keys, tuple(reversed(tiny.CAMERAS))) == tiny.CAMERAS
    with pytest.raises(CameraKeyError, match="missing"):
        match_cameras(loaded.camera_keys, ("observation.images.front", "observation.images.top"))


def test_one_time_per_sample_as_0_4_4_takes_it(loaded: LoadedLeRobot) -> None:
    """0.4.4's SmolVLA embeds one time per sample: the loader leaves per-position time off, a
    (B, H) time that is the same at every position goes through as (B,), and one that varies
    is refused with a typed error rather than passed to a model that cannot take it."""
    policy = loaded.policy
    assert policy.per_position_time is False
    prefix = policy.encode_prefix(observation(loaded, camera_images(5)))
    x = noise(10)
    per_sample, _ = policy.step(prefix, x, torch.full((B,), 0.4))
    uniform, _ = policy.step(prefix, x, torch.full((B, tiny.CHUNK), 0.4))
    assert torch.equal(per_sample, uniform)
    with pytest.raises(FlowTimeError, match="one time per sample"):
        policy.step(prefix, x, torch.linspace(0.1, 0.9, tiny.CHUNK).expand(B, -1))
    # The model itself refuses a (B, H) time: the flag's default is 0.4.4's truth.
    with pytest.raises(ValueError, match="batch_size"):
        policy.model.denoise_step(
            **prefix.arguments, x_t=x, timestep=torch.full((B, tiny.CHUNK), 0.4)
        )
