"""LeRobot 0.4.4's input conventions in the wrapper (policy/lerobot_flow.py): image padding
(pi0 centred with -1 before scaling, SmolVLA top-left with 0), the prompt's trailing newline,
cameras by ``image_features`` key, ``empty_cameras``, the normalization modes, and a
per-position flow time. The expected numbers are worked out by hand from LeRobot's source
(``modeling_pi0.resize_with_pad_torch``, ``modeling_smolvla.resize_with_pad`` and
``prepare_images``, ``processor_pi0.Pi0NewLineProcessor``, ``normalize_processor``), not from
the code under test.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from lerobot_standin import StandinConfig, StandinSmolVLAPolicy

from cueflow_rt.policy.errors import CameraKeyError, FlowTimeError, NormalizationError
from cueflow_rt.policy.lerobot_flow import (
    PI0_PADDING,
    PROMPT_NEWLINE_TYPES,
    SMOLVLA_PADDING,
    InputConverter,
    LeRobotFlowPolicy,
    Normalizer,
    load_lerobot_policy,
    match_cameras,
    policy_camera_keys,
    with_trailing_newline,
)
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.policy.tokenizer import WordTokenizer

torch.set_num_threads(1)
# No statistics needed where the test is not about normalization.
UNNORMALIZED = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"}


def white(h: int, w: int) -> Observation:
    images = torch.full((1, 1, 3, h, w), 255, dtype=torch.uint8)
    tokens, mask = WordTokenizer(StandinConfig().vocab, 4)(["pick"])
    return Observation(images, torch.zeros(1, 7), tokens, mask)


def pad_rows_and_columns(image: torch.Tensor) -> tuple[list[int], list[int]]:
    """Rows and columns of a (3, S, S) image holding none of the white picture (value 1)."""
    picture = torch.isclose(image, torch.ones_like(image), atol=1e-6).all(dim=0)
    rows = [int(r) for r in torch.nonzero(~picture.any(dim=1)).flatten()]
    cols = [int(c) for c in torch.nonzero(~picture.any(dim=0)).flatten()]
    return rows, cols


def test_pi0_pads_centred_with_minus_three_after_scaling() -> None:
    # 48 x 64 -> 224: ratio max(64/224, 48/224) = 2/7, resized int(48 * 7/2) = 168 rows x 224;
    # 56 rows of pad, divmod(56, 2) = 28 on top and 28 below; the pad value -1 is set before
    # the scaling x * 2 - 1, so it ends at -3.
    (image,), (mask,), _, _ = InputConverter(224, None, PI0_PADDING)(white(48, 64))
    rows, cols = pad_rows_and_columns(image[0])
    assert rows == [*range(28), *range(196, 224)] and cols == []
    assert torch.all(image[0, :, rows] == -3.0) and bool(mask.all())
    # 100 x 64 -> 224: 224 rows x int(64 * 2.24) = 143 columns; 81 columns of pad, 40 on the
    # left and 41 on the right (the odd one goes right).
    (image,), _, _, _ = InputConverter(224, None, PI0_PADDING)(white(100, 64))
    rows, cols = pad_rows_and_columns(image[0])
    assert rows == [] and cols == [*range(40), *range(183, 224)]
    assert torch.all(image[0, :, :, cols] == -3.0)


def test_smolvla_pads_left_and_top_with_minus_one_after_scaling() -> None:
    # The same sizes: SmolVLA puts all 56 rows on top (81 columns on the left), value 0 before
    # the scaling, -1 after it.
    (image,), _, _, _ = InputConverter(224, None, SMOLVLA_PADDING)(white(48, 64))
    rows, cols = pad_rows_and_columns(image[0])
    assert rows == list(range(56)) and cols == []
    assert torch.all(image[0, :, rows] == -1.0)
    (image,), _, _, _ = InputConverter(224, None, SMOLVLA_PADDING)(white(100, 64))
    _, cols = pad_rows_and_columns(image[0])
    assert cols == list(range(81))
    # Where the two conventions differ on a white picture: pad -3 against picture 1.
    (pi0,), _, _, _ = InputConverter(224, None, PI0_PADDING)(white(48, 64))
    (smol,), _, _, _ = InputConverter(224, None, SMOLVLA_PADDING)(white(48, 64))
    assert float((pi0 - smol).abs().max()) == pytest.approx(4.0, abs=1e-6)


def test_the_prompt_ends_in_one_newline_for_pi0_and_smolvla() -> None:
    assert with_trailing_newline(["pick up the bag", "grab it\n"]) == [
        "pick up the bag\n",
        "grab it\n",
    ]
    assert set(PROMPT_NEWLINE_TYPES) == {"pi0", "smolvla"}


# ---- cameras -------------------------------------------------------------------------------

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def test_cameras_are_matched_by_key_in_the_policys_order() -> None:
    assert match_cameras((WRIST, FRONT), [FRONT, WRIST]) == (WRIST, FRONT)
    with pytest.raises(CameraKeyError, match=r"missing \['observation.images.wrist'\]"):
        match_cameras((FRONT, WRIST), [FRONT])
    with pytest.raises(CameraKeyError, match=r"extra \['observation.images.top'\]"):
        match_cameras((FRONT,), [FRONT, "observation.images.top"])
    # Two cameras swapped in position but named alike still match by name.
    config: dict[str, Any] = {
        "empty_cameras": 1,
        "input_features": {
            WRIST: {"type": "VISUAL"},
            "observation.state": {"type": "STATE"},
            FRONT: {"type": "VISUAL"},
            "observation.images.empty_camera_0": {"type": "VISUAL"},
        },
    }
    assert policy_camera_keys(config) == (WRIST, FRONT)
    with pytest.raises(CameraKeyError, match="no camera"):
        policy_camera_keys({"input_features": {"observation.state": {"type": "STATE"}}})


def test_train_refuses_a_dataset_whose_camera_is_not_the_policys(tmp_path: Path) -> None:
    from test_lerobot_wrapper import KEY, write_v3_dataset

    from cueflow_rt.steer.train import train_adapter_main

    root = tmp_path / "dataset"
    write_v3_dataset(root)  # its one camera is KEY
    torch.manual_seed(0)
    base = StandinSmolVLAPolicy(StandinConfig(camera_keys=(WRIST,))).save_pretrained(
        tmp_path / "base"
    )
    argv = ["--base", f"lerobot:{base}", "--dataset", f"lerobot:{root}", "--out", str(tmp_path)]
    with pytest.raises(CameraKeyError, match=f"missing \\['{WRIST}'\\], extra \\['{KEY}'\\]"):
        train_adapter_main([*argv, "--steps", "1"])


def test_empty_cameras_follow_the_real_ones(tmp_path: Path) -> None:
    torch.manual_seed(0)
    config = StandinConfig(
        camera_keys=(FRONT,), empty_cameras=1, normalization_mapping=UNNORMALIZED
    )
    loaded = load_lerobot_policy(StandinSmolVLAPolicy(config).save_pretrained(tmp_path))
    assert loaded.camera_keys == (FRONT,)
    obs = white(32, 32)
    images, masks, *_ = loaded.policy.inputs(obs)
    # LeRobot's prepare_images: the present camera, then the missing one as -1 with mask 0.
    assert len(images) == 2 and bool(masks[0].all()) and not bool(masks[1].any())
    assert torch.all(images[1] == -1.0) and images[1].shape == images[0].shape
    # The model takes both: the empty camera's patches are in the prefix, all masked.
    prefix = loaded.policy.encode_prefix(obs)
    pad = prefix.arguments["prefix_pad_masks"][0]
    patches = config.num_patches
    assert bool(pad[:patches].all()) and not bool(pad[patches : 2 * patches].any())


# ---- normalization -------------------------------------------------------------------------


def test_quantile10_and_the_zero_range() -> None:
    q10, q90 = torch.tensor([0.0, 1.0, 2.0, 0.0]), torch.tensor([4.0, 1.0, 6.0, 1e-6])
    n = Normalizer("QUANTILE10", {"q10": q10, "q90": q90}, 5)
    x = torch.tensor([[3.0, 1.0, 2.0, 1e-6]])
    # 2 (x - q10) / (q90 - q10) - 1; only a zero range (dim 1) divides by 1e-8 instead - a
    # small one (dim 3) keeps its own (an eps added to every range would give 0.98 there).
    expected = torch.tensor([[0.5, -1.0, -1.0, 1.0, 0.0]])
    assert torch.equal(n.normalize(x), expected)
    torch.testing.assert_close(n.unnormalize(n.normalize(x), 4), x)
    with pytest.raises(NormalizationError, match="needs statistics"):
        Normalizer("QUANTILE10", {"q01": q10, "q99": q90}, 5)
    with pytest.raises(NormalizationError, match="'QUANTILE5' is not supported"):
        Normalizer("QUANTILE5", {}, 5)
    # MEAN_STD's inverse has no eps, as LeRobot's: a std of 0 gives back the mean exactly.
    m = Normalizer("MEAN_STD", {"mean": torch.ones(3), "std": torch.zeros(3)}, 3)
    assert torch.equal(m.unnormalize(torch.full((1, 3), 7.0), 3), torch.ones(1, 3))


def test_a_quantile10_policy_loads_and_round_trips(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    stats = {
        "observation.state.mean": torch.zeros(7),
        "observation.state.std": torch.ones(7),
        "action.q10": -torch.rand(7, generator=g),
        "action.q90": torch.rand(7, generator=g) + 0.1,
    }
    mapping = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "QUANTILE10"}
    config = StandinConfig(normalization_mapping=mapping)
    policy = load_lerobot_policy(StandinSmolVLAPolicy(config, stats).save_pretrained(tmp_path))
    actions = torch.randn(2, 8, 7, generator=g)
    normalized = policy.policy.normalize_actions(actions)
    span = stats["action.q90"] - stats["action.q10"]
    torch.testing.assert_close(normalized[..., :7], 2 * (actions - stats["action.q10"]) / span - 1)
    torch.testing.assert_close(policy.policy.unnormalize_actions(normalized), actions)


# ---- flow time -----------------------------------------------------------------------------


def per_position_policy(tmp_path: Path, enabled: bool) -> LeRobotFlowPolicy:
    torch.manual_seed(0)
    config = StandinConfig(per_position_time=enabled, normalization_mapping=UNNORMALIZED)
    return load_lerobot_policy(StandinSmolVLAPolicy(config).save_pretrained(tmp_path)).policy


def test_a_per_position_time_reaches_a_model_that_takes_it(tmp_path: Path) -> None:
    policy = per_position_policy(tmp_path / "on", True)
    model: Any = policy.model
    obs = white(32, 32)
    prefix = policy.encode_prefix(obs)
    x = torch.randn(1, 8, 8, generator=torch.Generator().manual_seed(1))
    ramp = torch.linspace(0.0, 0.9, 8)[None]  # 0 on the first (frozen) position
    velocity, feature = policy.step(prefix, x, ramp)
    with torch.no_grad():
        pad, cache = model._prefix_cache(*policy.inputs(obs))
        assert torch.equal(model.denoise_step(pad, cache, x, ramp), velocity)
    uniform, _ = policy.step(prefix, x, torch.full((1,), 0.5))
    same, _ = policy.step(prefix, x, torch.full((1, 8), 0.5))
    assert torch.equal(same, uniform) and (velocity - uniform).abs().max() > 1e-4
    assert feature.shape == (1, 8, 24)


def test_a_one_time_model_refuses_a_per_position_time(tmp_path: Path) -> None:
    policy = per_position_policy(tmp_path / "off", False)
    prefix = policy.encode_prefix(white(32, 32))
    x = torch.zeros(1, 8, 8)
    uniform, _ = policy.step(prefix, x, torch.full((1, 8), 0.3))  # the same everywhere: fine
    assert torch.equal(uniform, policy.step(prefix, x, torch.full((1,), 0.3))[0])
    with pytest.raises(FlowTimeError, match="one time per sample"):
        policy.step(prefix, x, torch.linspace(0.0, 0.9, 8)[None])
    with pytest.raises(FlowTimeError, match=r"need \(B,\) or \(B, H\)"):
        policy.step(prefix, x, torch.zeros(2))
