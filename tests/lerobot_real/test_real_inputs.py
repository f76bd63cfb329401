"""The wrapper's input and action conventions against real LeRobot 0.4.4's own functions (run in
.venv-lerobot): every normalization mode 0.4.4 has (QUANTILE10 included, and a zero range)
against its normalizer and unnormalizer steps; pi0's image path (centred, padded with -1 before
the scaling, so -3 after it; its empty cameras) against ``PI0Policy._preprocess_images`` and
``resize_with_pad_torch``, its state padding, its trailing newline against
``Pi0NewLineProcessor`` and its tokenizer step (pi0 itself cannot be built offline: ~3 B
parameters and a transformers branch); SmolVLA's ``empty_cameras`` through a real model."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

pytest.importorskip(
    "lerobot", reason="needs LeRobot 0.4.4: scripts/setup_lerobot.sh, .venv-lerobot"
)

import tiny_smolvla as tiny
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import PI0Policy, resize_with_pad_torch
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.processor import (
    NormalizerProcessorStep,
    TokenizerProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import (
    batch_to_transition,
    create_transition,
    transition_to_batch,
)
from lerobot.processor.core import TransitionKey

from cueflow_rt.policy.lerobot_flow import (
    PI0_PADDING,
    SMOLVLA_PADDING,
    HFTokenizer,
    InputConverter,
    Normalizer,
    load_lerobot_policy,
    with_trailing_newline,
)
from cueflow_rt.policy.protocol import Observation

torch.set_num_threads(1)
MODES = [m.value for m in NormalizationMode]
FEATURES = {
    "observation.state": PolicyFeature(FeatureType.STATE, (tiny.STATE_DIM,)),
    "action": PolicyFeature(FeatureType.ACTION, (tiny.ACTION_DIM,)),
}


def stats_with_a_zero_range() -> dict[str, dict[str, torch.Tensor]]:
    stats = tiny.normalizer_stats(3)
    for feature in stats.values():  # dim 2 constant: LeRobot divides by eps there
        for low, high in (("min", "max"), ("q01", "q99"), ("q10", "q90")):
            feature[high][2] = feature[low][2]
    return stats


def test_0_4_4_has_the_modes_the_wrapper_handles() -> None:
    assert "QUANTILE10" in MODES
    for mode in MODES:
        Normalizer(mode, tiny.normalizer_stats()["action"], tiny.PADDED_DIM)


@pytest.mark.parametrize("mode", MODES)
def test_normalization_matches_lerobots_steps(mode: str) -> None:
    stats = stats_with_a_zero_range()
    norm_map = {
        FeatureType.STATE: NormalizationMode(mode),
        FeatureType.ACTION: NormalizationMode(mode),
    }
    g = torch.Generator().manual_seed(4)
    state = torch.randn(3, tiny.STATE_DIM, generator=g) * 2
    action = torch.randn(3, tiny.ACTION_DIM, generator=g) * 2
    normalize = NormalizerProcessorStep(features=FEATURES, norm_map=norm_map, stats=stats)
    transition = create_transition(observation={"observation.state": state}, action=action)
    out = normalize(transition)
    ours_state = Normalizer(mode, stats["observation.state"], tiny.PADDED_DIM)
    ours_action = Normalizer(mode, stats["action"], tiny.PADDED_DIM)
    expected_state = out[TransitionKey.OBSERVATION]["observation.state"]
    assert torch.equal(ours_state.normalize(state)[:, : tiny.STATE_DIM], expected_state), mode
    assert torch.equal(ours_state.normalize(state)[:, tiny.STATE_DIM :], torch.zeros(3, 1))
    assert torch.equal(
        ours_action.normalize(action)[:, : tiny.ACTION_DIM], out[TransitionKey.ACTION]
    )
    # The inverse, on a padded model output as the wrapper receives it.
    model_out = torch.randn(3, tiny.PADDED_DIM, generator=g)
    unnormalize = UnnormalizerProcessorStep(features=FEATURES, norm_map=norm_map, stats=stats)
    expected = unnormalize(create_transition(action=model_out[:, : tiny.ACTION_DIM]))
    assert torch.equal(
        ours_action.unnormalize(model_out, tiny.ACTION_DIM), expected[TransitionKey.ACTION]
    )
    if mode != "IDENTITY":  # the check can fail: the statistics move the values
        assert not torch.equal(expected_state, state)


def pi0_preprocess(
    config: PI0Config, batch: dict[str, torch.Tensor]
) -> tuple[list[Any], list[Any]]:
    """``PI0Policy._preprocess_images`` on a policy shell: it reads only the config and the
    device of the parameters, so the 3 B model need not exist."""
    shell = SimpleNamespace(config=config, parameters=lambda: iter([torch.zeros(1)]))
    images, masks = PI0Policy._preprocess_images(shell, batch)  # type: ignore[arg-type]
    return images, masks


def pi0_config(cameras: int, empty: int, side: int = 224) -> PI0Config:
    features = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, side, side))
        for i in range(cameras)
    }
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (tiny.STATE_DIM,))
    config = PI0Config(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (tiny.ACTION_DIM,))},
        image_resolution=(side, side),
        empty_cameras=empty,
        device="cpu",
    )
    config.validate_features()
    return config


@pytest.mark.parametrize("shape", [(48, 64), (64, 48), (47, 65), (224, 224)])
def test_pi0_images_as_its_own_preprocessing(shape: tuple[int, int]) -> None:
    config = pi0_config(cameras=2, empty=1)
    g = torch.Generator().manual_seed(5)
    images = torch.randint(0, 256, (2, 2, 3, *shape), generator=g, dtype=torch.uint8)
    batch = {f"observation.images.cam{i}": images[:, i].float() / 255.0 for i in range(2)}
    expected, expected_masks = pi0_preprocess(config, batch)
    convert = InputConverter(224, None, PI0_PADDING, config.empty_cameras)
    tokens = torch.zeros(2, 3, dtype=torch.int64)
    ours, masks, *_ = convert(Observation(images, torch.zeros(2, 7), tokens, tokens > -1))
    assert len(ours) == len(expected) == 3
    for a, b in zip(ours, expected, strict=True):
        assert a.shape == b.shape == (2, 3, 224, 224)
        assert torch.allclose(a, b, rtol=0, atol=1e-6), (a - b).abs().max()
    for a, b in zip(masks, expected_masks, strict=True):
        assert torch.equal(a, b)
    if shape != (224, 224):  # -3 after the scaling, as LeRobot pads it
        assert float(expected[0].min()) == -3.0 and float(ours[0].min()) == -3.0
        resized = resize_with_pad_torch(batch["observation.images.cam0"], 224, 224)
        assert torch.equal(resized * 2.0 - 1.0, expected[0])
        # The check can fail: SmolVLA's padding (top-left, -1) is not pi0's.
        smolvla, *_ = InputConverter(224, None, SMOLVLA_PADDING)(
            Observation(images[:, :1], torch.zeros(2, 7), tokens, tokens > -1)
        )
        assert (smolvla[0][0] - expected[0]).abs().max() > 1.0


def test_pi0_state_is_normalized_then_zero_padded() -> None:
    stats = tiny.normalizer_stats()["observation.state"]
    state = torch.randn(2, tiny.STATE_DIM)
    ours = Normalizer("MEAN_STD", stats, 32).normalize(state)
    shell = SimpleNamespace(config=pi0_config(1, 0))
    normalized = (state - stats["mean"]) / (stats["std"] + 1e-8)
    expected = PI0Policy.prepare_state(shell, {"observation.state": normalized})  # type: ignore[arg-type]
    assert expected.shape == (2, 32) and torch.equal(ours, expected)


def test_the_prompt_ends_in_the_newline_pi0_adds(tmp_path: Path) -> None:
    tasks = ["pick up the red bag", "give me the cube\n", ""]
    step = Pi0NewLineProcessor()
    expected = step(create_transition(complementary_data={"task": list(tasks)}))
    assert with_trailing_newline(tasks) == expected[TransitionKey.COMPLEMENTARY_DATA]["task"]
    # The project's tokenizer equals LeRobot's tokenizer step on the same files, padded to
    # max_length as pi0's processor pads (PaliGemma's tokenizer itself is not available here).
    vlm = tiny.write_vlm(tmp_path / "vlm")
    ours_ids, ours_mask = HFTokenizer(str(vlm), 10, newline=True)(tasks[:2])
    batch = batch_to_transition(
        {"task": with_trailing_newline(tasks[:2]), "observation.state": torch.zeros(2, 7)}
    )
    tokenized = transition_to_batch(
        TokenizerProcessorStep(tokenizer_name=str(vlm), max_length=10)(batch)
    )
    assert torch.equal(ours_ids, tokenized["observation.language.tokens"])
    assert torch.equal(ours_mask, tokenized["observation.language.attention_mask"].bool())
    assert ours_ids.shape == (2, 10)


def test_smolvla_empty_cameras_through_the_real_model(tmp_path: Path) -> None:
    vlm = tiny.write_vlm(tmp_path / "vlm")
    config = tiny.smolvla_config(vlm, empty_cameras=1)
    policy = tiny.save_smolvla(tmp_path / "policy", config)
    loaded = load_lerobot_policy(tmp_path / "policy")
    assert loaded.camera_keys == tiny.CAMERAS  # the placeholder is LeRobot's, not the caller's
    lerobot_policy = SmolVLAPolicy.from_pretrained(str(tmp_path / "policy")).eval()
    assert len(lerobot_policy.config.image_features) == 3
    g = torch.Generator().manual_seed(6)
    images = torch.randint(0, 256, (1, 2, 3, 32, 32), generator=g, dtype=torch.uint8)
    tokens, mask = loaded.tokenizer(["pick up the bag"])
    obs = Observation(images, torch.randn(1, 7, generator=g), tokens, mask)
    batch = {key: images[:, i].float() / 255.0 for i, key in enumerate(tiny.CAMERAS)}
    expected_images, expected_masks = lerobot_policy.prepare_images(batch)
    ours_images, ours_masks, *_ = loaded.policy.inputs(obs)
    assert len(ours_images) == len(expected_images) == 3
    for a, b in zip(ours_images, expected_images, strict=True):
        assert torch.equal(a, b)
    assert [m.tolist() for m in ours_masks] == [m.tolist() for m in expected_masks]
    del policy
