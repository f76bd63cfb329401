"""The policy's view options: the workspace crop of the third-person view (through the cue's own
transform), the wrist view without padding, GroupNorm in the stem, and training augmentation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cueflow_rt._rust import CueflowError
from cueflow_rt.grounding.transform import ImageGeometryError, PolicyImageTransform
from cueflow_rt.policy.augment import (
    ImageAugmentConfig,
    augment_images,
    channel_swap,
    colour_jitter,
    hue_rotation,
    hue_rotation_matrices,
    random_shift,
    shift_grid,
)
from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.config import BaseConfig, config_from_dict, config_to_dict, read_config
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError, ViewConfigError
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.train import augmented, check_dataset_views

ROI = (240, 48, 672, 672)
REPO = Path(__file__).resolve().parents[1]


def _gradient_frame(width: int = 1280, height: int = 720) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


# ---- the transform's region of interest ---------------------------------------------------


def test_roi_transform_is_the_cut_region_resized_with_no_padding() -> None:
    t = PolicyImageTransform(1280, 720, 64, 64, 4, roi=ROI)
    frame = _gradient_frame()
    x, y, w, h = ROI
    want = cv2.resize(frame[y : y + h, x : x + w], (64, 64), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(t.apply(frame), want)
    assert t.resized_size == (64, 64) and t.offset == (0, 0)


def test_roi_maps_points_patches_and_indices_through_the_cut() -> None:
    t = PolicyImageTransform(1280, 720, 64, 64, 4, roi=ROI)
    x, y, w, _ = ROI
    s = 64 / w
    # The region's corners land on the policy image's corners (pixel-centre convention).
    corners = t.to_policy(np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y + w - 0.5]]))
    np.testing.assert_allclose(corners, [[-0.5, -0.5], [63.5, 63.5]])
    # One patch is w / 16 = 42 source pixels: source pixel (x + 42 * c + 20, ...) is patch c.
    for r, c in ((0, 0), (3, 7), (15, 15)):
        point = (x + 42 * c + 20.0, y + 42 * r + 20.0)
        assert t.patch_index(point) == (r, c)
        col, row = t.to_patch(np.array([point]))[0]
        assert abs(col - c) < 0.5 and abs(row - r) < 0.5
    assert s == pytest.approx(64 / 672)


def test_a_mask_and_its_cue_patch_stay_together_under_the_crop() -> None:
    """A mask drawn in the source lands, through ``apply``, on the patch ``patch_index`` names."""
    t = PolicyImageTransform(1280, 720, 64, 64, 4, roi=ROI)
    mask = np.zeros((720, 1280), np.uint8)
    cv2.circle(mask, (600, 400), 12, 1, -1)
    view = t.apply(mask, interpolation=cv2.INTER_NEAREST)
    rows, cols = np.nonzero(view)
    patch = (int(np.mean(rows)) // 4, int(np.mean(cols)) // 4)
    assert t.patch_index((600.0, 400.0)) == patch


@pytest.mark.parametrize(
    ("roi", "words"),
    [
        ((700, 48, 672, 672), "outside"),  # past the right edge
        ((-1, 0, 672, 672), "outside"),
        ((240, 48, 672, 640), "aspect"),  # not square: the cut would need padding
        ((240, 48, 600, 600), "whole number"),  # 600 / 16 patches is not whole pixels
        ((240, 48, 0, 0), "positive"),
        ((240.0, 48, 672, 672), "integers"),
    ],
)
def test_a_bad_roi_is_a_typed_error(roi: tuple[int, int, int, int], words: str) -> None:
    with pytest.raises(ImageGeometryError, match=words) as caught:
        PolicyImageTransform(1280, 720, 64, 64, 4, roi=roi)
    assert isinstance(caught.value, CueflowError)


def test_a_frame_of_another_size_is_refused_before_cutting() -> None:
    t = PolicyImageTransform(1280, 720, 64, 64, 4, roi=ROI)
    with pytest.raises(ValueError, match="expects 1280x720"):
        t.apply(np.zeros((480, 640, 3), np.uint8))


# ---- BaseConfig's view options ------------------------------------------------------------


def test_default_views_are_the_letterbox_of_before() -> None:
    c = BaseConfig()
    t = c.image_transform(1280, 720)
    assert (t.mode, t.roi, t.resized_size, t.offset) == ("letterbox", None, (64, 36), (0, 14))
    wrist = c.image_transform(640, 480, "wrist")
    assert (wrist.mode, wrist.roi, wrist.offset) == ("letterbox", None, (0, 8))
    assert c.view_options == {"third_person_roi": None, "wrist_fit": "letterbox"}


def test_crop_options_reach_both_cameras_transforms() -> None:
    c = BaseConfig(third_person_roi=ROI, wrist_fit="crop")
    assert c.image_transform(1280, 720).roi == ROI
    wrist = c.image_transform(640, 480, "wrist")
    assert wrist.mode == "crop" and wrist.resized_size == (85, 64) and wrist.offset == (-11, 0)
    with pytest.raises(ImageGeometryError, match="outside"):
        c.image_transform(640, 480)  # the region is in the 1280x720 frame's pixels
    with pytest.raises(ViewConfigError, match="camera"):
        c.image_transform(1280, 720, "overhead")


@pytest.mark.parametrize(
    "overrides",
    [
        {"third_person_roi": (0, 0, 672, 336)},
        {"third_person_roi": (0, 0, 600, 600)},
        {"third_person_roi": (-4, 0, 672, 672)},
        {"wrist_fit": "stretch"},
    ],
)
def test_bad_view_options_are_typed_config_errors(overrides: dict[str, object]) -> None:
    with pytest.raises(ViewConfigError):
        BaseConfig(**overrides)  # type: ignore[arg-type]


def test_shipped_checkpoint_configs_read_as_before_and_their_weights_load() -> None:
    """The new fields default to the old behaviour: a config.json without them reads to views
    of letterbox and no stem norm, and the shipped weights load strictly (same modules)."""
    path = REPO / "checkpoints" / "base" / "config.json"
    if not path.exists():
        pytest.skip("no shipped base checkpoint in this checkout")
    raw = json.loads(path.read_text())["config"]
    assert "third_person_roi" not in raw
    config = read_config(BaseConfig, path, "cueflow_base")
    assert config.third_person_roi is None and config.wrist_fit == "letterbox"
    assert not config.stem_group_norm
    model = load_base(path.parent)  # strict state-dict load
    assert sorted(model.state_dict()) == sorted(CueflowVLA(config).state_dict())


def test_view_options_survive_the_config_json() -> None:
    c = BaseConfig(third_person_roi=ROI, wrist_fit="crop", stem_group_norm=True)
    again = config_from_dict(BaseConfig, json.loads(json.dumps(config_to_dict(c))))
    assert again == c and again.third_person_roi == ROI


def test_training_refuses_a_corpus_recorded_with_other_views() -> None:
    class Corpus:
        def __init__(self) -> None:
            self.view_options = {"third_person_roi": list(ROI), "wrist_fit": "letterbox"}

    check_dataset_views(Corpus(), BaseConfig(third_person_roi=ROI))  # type: ignore[arg-type]
    with pytest.raises(ViewConfigError, match="recorded with views"):
        check_dataset_views(Corpus(), BaseConfig())  # type: ignore[arg-type]


# ---- GroupNorm in the stem ----------------------------------------------------------------


def test_group_norm_stem_is_opt_in_and_keeps_the_default_modules() -> None:
    plain = CueflowVLA(BaseConfig())
    normed = CueflowVLA(BaseConfig(stem_group_norm=True))
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in plain.stem.modules())
    norms = [m for m in normed.stem.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert [n.num_channels for n in norms] == list(BaseConfig().image_channels)
    # Without the option the stem's parameters keep their names (checkpoints load unchanged).
    assert [k for k in plain.state_dict() if k.startswith("stem.")] == [
        "stem.convs.0.weight", "stem.convs.0.bias", "stem.convs.2.weight",
        "stem.convs.2.bias", "stem.convs.4.weight", "stem.convs.4.bias",
        "stem.convs.6.weight", "stem.convs.6.bias", "stem.proj.weight", "stem.proj.bias",
    ]  # fmt: skip
    images = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    assert normed.stem(images).shape == plain.stem(images).shape == (2, 16, 128)


# ---- augmentation -------------------------------------------------------------------------


def _generator(seed: int = 0) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def test_random_shift_moves_content_and_the_cue_with_the_third_person_image() -> None:
    images = torch.zeros((8, 2, 3, 32, 32), dtype=torch.uint8)
    images[:, :, :, 16, 12] = 255  # one bright pixel in each image
    cue = torch.zeros((8, 8, 8))
    cue[:, 4, 3] = 1.0  # the cue cell holding pixel (x=12, y=16) at 4 px a cell
    shifted, moved = random_shift(images, 4, _generator(), cue, cue_patch=4)
    assert moved is not None
    for b in range(8):
        ys, xs = torch.nonzero(shifted[b, 0, 0] == 255, as_tuple=True)
        dx, dy = int(xs[0]) - 12, int(ys[0]) - 16
        assert abs(dx) <= 4 and abs(dy) <= 4
        # The cue's centre of mass moved by the same amount in cells.
        rows, cols = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
        total = moved[b].sum()
        cx, cy = float((moved[b] * cols).sum() / total), float((moved[b] * rows).sum() / total)
        assert cx == pytest.approx(3 + dx / 4, abs=1e-5)
        assert cy == pytest.approx(4 + dy / 4, abs=1e-5)
    # Cameras draw their own shifts; some sample differs between them.
    assert not torch.equal(shifted[:, 0], shifted[:, 1])


def test_shift_grid_by_whole_cells_is_a_translation() -> None:
    grid = torch.arange(16.0).reshape(1, 4, 4)
    moved = shift_grid(grid, torch.tensor([[1.0, 0.0]]))
    np.testing.assert_allclose(moved[0, :, 1:], grid[0, :, :3])
    np.testing.assert_allclose(moved[0, :, 0], 0.0)


def test_colour_jitter_is_mild_seeded_and_uint8() -> None:
    images = torch.full((4, 2, 3, 8, 8), 128, dtype=torch.uint8)
    images[..., :4] = 64
    a = colour_jitter(images, 0.1, _generator(1))
    b = colour_jitter(images, 0.1, _generator(1))
    assert a.dtype == torch.uint8 and torch.equal(a, b)
    assert not torch.equal(a, images)
    # Up to 10 % brightness, 10 % contrast, 5 % gain: within about 26 % of the original.
    ratio = a.float() / images.float()
    assert float(ratio.min()) > 0.74 and float(ratio.max()) < 1.3


def test_channel_swap_permutes_whole_samples_alike_in_every_camera() -> None:
    images = torch.zeros((64, 2, 3, 4, 4), dtype=torch.uint8)
    images[:, :, 0], images[:, :, 1], images[:, :, 2] = 10, 20, 30
    swapped = channel_swap(images, 0.5, _generator(2))
    assert torch.equal(swapped, channel_swap(images, 0.5, _generator(2)))  # seeded
    colours = swapped[:, :, :, 0, 0]  # (B, cameras, 3)
    assert torch.equal(colours[:, 0], colours[:, 1])  # both cameras, one permutation
    assert all(sorted(c.tolist()) == [10, 20, 30] for c in colours[:, 0])  # a permutation
    kept = (colours[:, 0] == torch.tensor([10, 20, 30], dtype=torch.uint8)).all(dim=1)
    assert 16 <= int(kept.sum()) <= 48  # about half are kept as they are
    seen = {tuple(c.tolist()) for c in colours[:, 0]}
    assert len(seen) == 6  # every order turns up among 64 samples
    assert torch.equal(channel_swap(images, 0.0, _generator()), images)
    assert not (channel_swap(images, 1.0, _generator())[:, 0, :, 0, 0] == colours.new_tensor(
        [10, 20, 30])).all(dim=1).any()  # fmt: skip


def test_hue_rotation_keeps_greys_turns_colours_alike_in_every_camera() -> None:
    images = torch.zeros((64, 2, 3, 4, 4), dtype=torch.uint8)
    images[..., :2, :] = torch.tensor([236, 128, 178], dtype=torch.uint8)[:, None, None]  # pink
    images[..., 2:, :] = 24  # black: on the grey axis
    turned = hue_rotation(images, 0.5, _generator(4))
    assert torch.equal(turned, hue_rotation(images, 0.5, _generator(4)))  # seeded
    assert torch.equal(turned[..., 2:, :], images[..., 2:, :])  # greys never move
    pink = turned[:, :, :, 0, 0].float()  # (B, cameras, 3)
    assert torch.equal(pink[:, 0], pink[:, 1])  # both cameras, one angle
    kept = (pink[:, 0] == images[:, 0, :, 0, 0].float()).all(dim=1)
    assert 16 <= int(kept.sum()) <= 48  # about half are kept as they are
    # A rotation about the grey axis keeps the mean and the distance from grey (up to the
    # rounding and the clipping to uint8).
    original = images[0, 0, :, 0, 0].float()
    assert torch.allclose(pink.mean(dim=-1), original.mean().expand(64, 2), atol=2.0)
    spread = (pink - pink.mean(dim=-1, keepdim=True)).norm(dim=-1)
    assert float((spread - (original - original.mean()).norm()).abs().max()) < 12.0
    # Among the turned samples some land on a pale blue: blue the largest channel.
    assert int((pink[~kept, 0].argmax(dim=-1) == 2).sum()) > 0
    assert torch.equal(hue_rotation(images, 0.0, _generator()), images)


def test_a_third_of_a_turn_of_hue_is_a_channel_cycle() -> None:
    rotation = hue_rotation_matrices(torch.tensor([2 * torch.pi / 3]))[0]
    cycle = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert torch.allclose(rotation, cycle, atol=1e-6)
    assert torch.allclose(rotation @ rotation.T, torch.eye(3), atol=1e-6)


def test_augmentation_off_leaves_the_batch_and_the_generator_alone() -> None:
    batch = Batch(
        images=torch.randint(0, 256, (2, 2, 3, 32, 32), dtype=torch.uint8),
        state=torch.zeros(2, 7),
        actions=torch.zeros(2, 8, 7),
        cue=torch.rand(2, 8, 8),
        episode=torch.tensor([0, 1]),
        instructions=("a", "b"),
        deploy_instructions=(None, None),
    )
    g = _generator(3)
    state = g.get_state()
    assert augmented(batch, ImageAugmentConfig(), g) is batch
    assert torch.equal(g.get_state(), state)
    on = augmented(batch, ImageAugmentConfig(shift_px=4, colour_jitter=0.1), g)
    assert on.images.shape == batch.images.shape and not torch.equal(on.images, batch.images)
    assert torch.equal(on.state, batch.state) and torch.equal(on.actions, batch.actions)
    images, cue = augment_images(batch.images, ImageAugmentConfig(shift_px=2), _generator(), None)
    assert cue is None and images.shape == batch.images.shape


@pytest.mark.parametrize(
    "kwargs",
    [
        {"shift_px": -1},
        {"colour_jitter": 1.0},
        {"colour_jitter": -0.1},
        {"channel_swap": 1.5},
        {"hue_rotation": -0.5},
    ],
)
def test_bad_augmentation_settings_are_typed_errors(kwargs: dict[str, float]) -> None:
    with pytest.raises(AugmentConfigError):
        ImageAugmentConfig(**kwargs)  # type: ignore[arg-type]


def test_a_shift_of_half_the_image_is_refused() -> None:
    with pytest.raises(AugmentConfigError, match="leaves nothing"):
        random_shift(torch.zeros((1, 1, 3, 8, 8), dtype=torch.uint8), 4, _generator())


def test_the_cue_peaks_where_the_cropped_policy_sees_the_object() -> None:
    from cueflow_rt.grounding.cue import CueConfig, make_cue

    mask = np.zeros((720, 1280), bool)
    mask[380:420, 580:620] = True  # centred on (599.5, 399.5)
    for roi in (None, ROI):
        t = BaseConfig(third_person_roi=roi).image_transform(1280, 720)
        cue = make_cue(t, mask, CueConfig())
        peak = np.unravel_index(int(np.argmax(cue)), cue.shape)
        assert (int(peak[0]), int(peak[1])) == t.patch_index((599.5, 399.5)), roi


# ---- the command line ---------------------------------------------------------------------


def test_train_base_runs_with_every_option_on(tmp_path: Path) -> None:
    from cueflow_rt import cli

    config = tmp_path / "model.json"
    config.write_text(json.dumps({"stem_group_norm": True, "wrist_fit": "crop"}))
    argv = [
        "train", "base", "--tiny", "--model-config", str(config), "--dataset", "synthetic:2",
        "--steps", "2", "--batch-size", "4", "--warmup-steps", "1", "--save-every", "2",
        "--threads", "1", "--random-shift", "2", "--colour-jitter", "0.1", "--channel-swap", "0.5",
        "--prompt-noise", "0.5",
    ]  # fmt: skip
    assert cli.main([*argv, "--out", str(tmp_path / "run")]) == 0
    saved = load_base(tmp_path / "run").config
    assert saved.stem_group_norm and saved.wrist_fit == "crop"


@pytest.mark.parametrize(
    "flags",
    [
        ["--colour-jitter", "1.5"],
        ["--channel-swap", "-0.5"],
        ["--random-shift", "-1"],
        ["--prompt-noise", "1.5"],
        ["--language-grounding", "-1"],
        ["--language-grounding", "0.5", "--visual-prompt"],
        ["--visual-prompt", "--random-shift", "2"],
        ["--visual-prompt", "--state-noise", "0.02"],
        ["--state-noise", "-0.1"],
    ],
)
def test_train_base_refuses_bad_or_unused_augmentation(
    tmp_path: Path, flags: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt import cli

    argv = ["train", "base", "--tiny", "--dataset", "synthetic:2", "--steps", "1",
            "--threads", "1", "--out", str(tmp_path / "run")]  # fmt: skip
    assert cli.main([*argv, *flags]) == 2
    assert "cueflow train base:" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_train_adapter_runs_with_augmentation_and_refuses_a_bad_one(tmp_path: Path) -> None:
    from cueflow_rt.policy.train import train_base_main
    from cueflow_rt.steer.train import train_adapter_main

    run = ["--dataset", "synthetic:2", "--steps", "2", "--batch-size", "4", "--warmup-steps",
           "1", "--save-every", "2", "--threads", "1"]  # fmt: skip
    assert train_base_main([*run, "--tiny", "--out", str(tmp_path / "base")]) == 0
    adapter = [*run, "--base", str(tmp_path / "base"), "--random-shift", "2"]
    assert (
        train_adapter_main([*adapter, "--colour-jitter", "0.1", "--out", str(tmp_path / "a")]) == 0
    )
    assert train_adapter_main([*adapter, "--colour-jitter", "2", "--out", str(tmp_path / "b")]) == 2


def test_augmented_batches_move_the_cue_by_the_images_cells() -> None:
    images = torch.zeros((4, 2, 3, 32, 32), dtype=torch.uint8)
    images[:, 0, :, 16, 12] = 255
    cue = torch.zeros((4, 8, 8))
    cue[:, 4, 3] = 1.0
    batch = Batch(images, torch.zeros(4, 7), torch.zeros(4, 8, 7), cue, torch.arange(4),
                  ("a",) * 4, (None,) * 4)  # fmt: skip
    out = augmented(batch, ImageAugmentConfig(shift_px=4), _generator(5))
    for b in range(4):
        _, xs = torch.nonzero(out.images[b, 0, 0] == 255, as_tuple=True)
        cols = torch.arange(8.0)[None, :].expand(8, 8)
        cx = float((out.cue[b] * cols).sum() / out.cue[b].sum())
        assert cx == pytest.approx(3 + (int(xs[0]) - 12) / 4, abs=1e-5)  # 32 px / 8 cells


def test_a_trained_base_fine_tunes_into_other_views_and_keeps_its_architecture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt.policy.train import train_base_main

    run = ["--dataset", "synthetic:2", "--steps", "2", "--batch-size", "4", "--warmup-steps",
           "1", "--save-every", "2", "--threads", "1"]  # fmt: skip
    assert train_base_main([*run, "--tiny", "--out", str(tmp_path / "letterbox")]) == 0
    before = load_base(tmp_path / "letterbox")
    views = tmp_path / "views.json"
    views.write_text(json.dumps({"wrist_fit": "crop"}))
    tuned = ["--init", str(tmp_path / "letterbox"), "--model-config", str(views)]
    assert train_base_main([*run, *tuned, "--out", str(tmp_path / "crop")]) == 0
    after = load_base(tmp_path / "crop")
    assert after.config.wrist_fit == "crop" and before.config.wrist_fit == "letterbox"
    assert after.config == config_from_dict(
        BaseConfig, {**config_to_dict(before.config), "wrist_fit": "crop"}
    )
    shapes = {k: v.shape for k, v in before.state_dict().items()}
    assert {k: v.shape for k, v in after.state_dict().items()} == shapes

    views.write_text(json.dumps({"wrist_fit": "crop", "width": 64}))
    assert train_base_main([*run, *tuned, "--out", str(tmp_path / "wider")]) == 2
    assert "width cannot change" in capsys.readouterr().err
    assert not (tmp_path / "wider").exists()
