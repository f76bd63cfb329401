"""Baselines: the MOKA-like geometric dual system (back-projection, success through the harness,
no ground truth), the VP-VLA-style visual prompt (overlay at the cue peak, grounding head,
``cueflow train base --visual-prompt`` on a tiny model) and its method."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from cueflow_rt.baselines.geometric import GeometricMethod, estimate_grasp
from cueflow_rt.baselines.visual_prompt import (
    GroundingHead,
    PrefixTap,
    PromptStyle,
    VisualPromptMethod,
    VisualPromptObjective,
    VisualPromptOption,
    draw_visual_prompt,
    grounding_loss,
    overlay_images,
    peak_pixel,
    read_style,
    visual_prompt_loss,
)
from cueflow_rt.eval.rollout import run_episode
from cueflow_rt.grounding import (
    GENERIC_COMMAND,
    OfflineBackend,
    PolicyImageTransform,
    gaussian_cue,
    zero_cue,
)
from cueflow_rt.grounding.types import TargetMask
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.data import collate_samples
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseObjective, FlowObjective, train_base_main
from cueflow_rt.sim.camera import Camera
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)


def scene(seed: int, setting: Setting = Setting.I) -> Scene:
    return build_scene(setting, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())


def instruction_for(s: Scene) -> str:
    bag = s.target_bag
    if bag.spec.tag_value is not None:
        return f"Put bag with order number {bag.spec.tag_value} into the box"
    return f"Pick the {bag.spec.descriptor.value} bag and put it into the box"


def geometric(recorder: Recorder) -> GeometricMethod:
    return GeometricMethod(OfflineBackend(), recorder.kinematics)


# -- MOKA-like ----------------------------------------------------------------------------------


def test_back_projection_of_the_true_mask_lands_on_the_handle(recorder: Recorder) -> None:
    for setting, seed in [(Setting.I, 0), (Setting.II, 1), (Setting.III, 2)]:
        s = scene(seed, setting)
        camera = s.third_person.camera(0)
        frame = recorder.renderer.render(s.world, camera, with_ids=True)
        mask = TargetMask.from_mask(frame.object_mask(s.target), 1.0, s.target)
        estimate = estimate_grasp(mask, Camera(camera.intrinsics, camera.pose))
        assert estimate is not None
        error = np.linalg.norm(np.asarray(estimate.grasp_point) - s.target_bag.grasp_point)
        assert error < 0.028, (setting, seed, error)  # inside the rules' 3 cm grasp radius


def test_geometric_baseline_delivers_seeded_setting_i_bags(recorder: Recorder) -> None:
    method = geometric(recorder)
    results = []
    for seed in range(4):
        s = scene(seed)
        results.append(run_episode(s, method, recorder, instruction_for(s), execution_horizon=1))
    assert all(r.refusal is None for r in results), [r.refusal for r in results]
    assert sum(r.success for r in results) >= 3, [r.outcome for r in results]


def test_geometric_baseline_refuses_without_a_cue(recorder: Recorder) -> None:
    s = scene(3)
    result = run_episode(
        s, geometric(recorder), recorder, "give me the bag with order number 9", max_steps=50
    )
    assert result.outcome is None and result.steps == 0
    assert result.refusal is not None and result.refusal.startswith(("not_found", "hidden"))


def test_geometric_baseline_plans_from_pixels_not_from_the_world(recorder: Recorder) -> None:
    """Moving the bags in the state after the frame was rendered changes nothing it plans."""
    s = scene(5)
    frame = recorder.renderer.render(s.world, s.third_person.camera(0)).rgb
    method = geometric(recorder)
    assert method.begin(s, frame, instruction_for(s)) is None
    first = method.estimate
    plan = [seg.targets for seg in method.expert.plan.segments]  # type: ignore[union-attr]
    for bag in s.world.bags:
        bag.pose = Pose.from_xyz_yaw(0.9, -0.5, 0.0, 1.0)  # out of reach, invisible to it
    assert method.begin(s, frame, instruction_for(s)) is None
    assert method.estimate == first
    again = [seg.targets for seg in method.expert.plan.segments]  # type: ignore[union-attr]
    assert all(
        np.array_equal(a, b)
        for x, y in zip(plan, again, strict=True)
        for a, b in zip(x, y, strict=True)
    )
    with pytest.raises(ValueError, match="pixel"):
        from cueflow_rt.sim.oracle import OracleBackend

        oracle = OracleBackend(
            s.world, recorder.renderer.render(s.world, s.third_person.camera(0), with_ids=True)
        )
        GeometricMethod(oracle, recorder.kinematics)


# -- VP-VLA-style -------------------------------------------------------------------------------


def test_the_visual_prompt_sits_at_the_cue_peak() -> None:
    transform = PolicyImageTransform(64, 64, width=64, height=64, patch_size=4)
    cue = gaussian_cue(transform, (41.0, 18.0))  # source == policy image here
    image = np.full((3, 64, 64), 90, dtype=np.uint8)
    style = PromptStyle()
    drawn = draw_visual_prompt(image, cue, style)
    changed = np.any(drawn != image, axis=0)
    ys, xs = np.nonzero(changed)
    centre = peak_pixel(cue, 64)
    assert centre is not None
    r, c = np.unravel_index(int(np.argmax(cue)), cue.shape)
    assert centre == ((c + 0.5) * 4 - 0.5, (r + 0.5) * 4 - 0.5)
    assert abs(centre[0] - 41.0) <= 2 and abs(centre[1] - 18.0) <= 2
    # The mark is symmetric about the peak: its pixels average to the peak's pixel.
    assert abs(xs.mean() - centre[0]) < 0.5 and abs(ys.mean() - centre[1]) < 0.5
    assert tuple(drawn[:, round(centre[1] - 0.5), round(centre[0] - 0.5)]) == style.colour
    assert np.array_equal(draw_visual_prompt(image, zero_cue(transform)), image)
    # Batched: only the prompted (third-person) camera changes.
    images = torch.from_numpy(np.stack([np.stack([image, image])] * 2))
    out = overlay_images(images, torch.from_numpy(np.stack([cue, cue])))
    assert torch.equal(out[:, 1], images[:, 1])
    assert torch.equal(out[0, 0], torch.from_numpy(drawn))


def test_grounding_head_tiles_the_cue_grid_and_its_loss_prefers_the_cue() -> None:
    config = tiny_base_config()
    head = GroundingHead(config)
    rows, cols = config.cue_grid
    memory = torch.randn(3, config.num_visual_tokens + 5, config.width)
    assert head(memory).shape == (3, rows, cols)
    cue = torch.zeros(2, rows, cols)
    cue[0, 2, 5] = 1.0
    right = torch.full((2, rows, cols), -5.0)
    right[:, 2, 5] = 5.0
    wrong = torch.full((2, rows, cols), -5.0)
    wrong[:, 6, 1] = 5.0
    assert float(grounding_loss(right, cue)) < float(grounding_loss(wrong, cue))
    # The zero cue (sample 1) adds nothing.
    assert torch.isclose(grounding_loss(right, cue), grounding_loss(right[:1], cue[:1]))


def test_visual_prompt_loss_trains_the_head_and_the_prefix() -> None:
    torch.manual_seed(0)
    config = tiny_base_config()
    model = CueflowVLA(config)
    head = GroundingHead(config)
    tap = PrefixTap(model)
    data = SyntheticFlowDataset(config, episodes=2, seed=0)
    batch = collate_samples([data[i] for i in range(4)])
    tokenizer = WordTokenizer(config.vocab, config.max_tokens)
    loss, metrics = visual_prompt_loss(
        model, head, tap, tokenizer, batch, torch.Generator().manual_seed(0), grounding_weight=0.5
    )
    loss.backward()  # type: ignore[no-untyped-call]
    assert metrics["grounding"] > 0 and np.isfinite(metrics["loss"])
    assert head.out.weight.grad is not None and float(head.out.weight.grad.abs().sum()) > 0
    stem = next(model.stem.parameters()).grad
    assert stem is not None and float(stem.abs().sum()) > 0
    tap.close()


def test_train_base_visual_prompt_tiny_run_and_its_method(
    tmp_path: Path, recorder: Recorder
) -> None:
    from cueflow_rt import cli
    from cueflow_rt.policy.checkpoint import load_base, save_base

    out = tmp_path / "vp"
    argv = [
        "train", "base", "--tiny", "--visual-prompt", "--dataset", "synthetic:2",
        "--steps", "3", "--batch-size", "4", "--warmup-steps", "1", "--save-every", "3",
        "--out", str(out), "--threads", "1",
    ]  # fmt: skip
    assert cli.main(argv) == 0
    assert (out / "grounding_head.safetensors").exists()
    assert read_style(out) == PromptStyle()
    base = load_base(out)
    # A plain base is not the VP row.
    save_base(tmp_path / "plain", base)
    with pytest.raises(FileNotFoundError):
        read_style(tmp_path / "plain")
    # The tiny model's 32 px views come from a recorder at its resolution.
    from cueflow_rt.sim.record import RecordConfig

    tiny = Recorder(
        recorder.kinematics,
        recorder.profile,
        RecordConfig(image_size=base.config.image_size, cue_patch=base.config.cue_patch),
    )
    method = VisualPromptMethod(ChunkPredictor(base), OfflineBackend(), read_style(out))
    s = scene(2, Setting.II)
    result = run_episode(s, method, tiny, instruction_for(s), execution_horizon=4, max_steps=8)
    assert result.refusal is None and result.steps == 8 and result.chunks == 2
    assert method._cue is not None and method._prompt == GENERIC_COMMAND


def test_visual_prompt_training_resumes_exactly_and_differs_from_plain(tmp_path: Path) -> None:
    from cueflow_rt.policy.grounding_head import load_head
    from cueflow_rt.policy.loop import LoopConfig
    from cueflow_rt.policy.train import BaseTrainConfig, train_base

    cfg = tiny_base_config()
    ds = SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=2)
    loop = LoopConfig(steps=4, batch_size=4, lr=1e-3, warmup_steps=1, save_every=100)
    vp = BaseTrainConfig(loop=loop, objective=VisualPromptObjective(grounding_weight=0.5))
    straight = train_base(ds, cfg, vp, tmp_path / "straight")
    train_base(ds, cfg, vp, tmp_path / "resumed", stop_after=2)
    resumed = train_base(ds, cfg, vp, tmp_path / "resumed")
    a, b = straight.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    ha = load_head(tmp_path / "straight", cfg).state_dict()
    hb = load_head(tmp_path / "resumed", cfg).state_dict()
    assert all(torch.equal(ha[k], hb[k]) for k in ha)
    torch.manual_seed(loop.seed)  # the run's initialization: the model, then the head
    CueflowVLA(cfg)
    initial = GroundingHead(cfg).state_dict()
    assert not torch.equal(ha["out.weight"], initial["out.weight"])  # the head trained
    plain = train_base(ds, cfg, BaseTrainConfig(loop=loop), tmp_path / "plain").state_dict()
    assert not all(torch.equal(a[k], plain[k]) for k in a)
    assert not (tmp_path / "plain" / "visual_prompt.json").exists()


class PlainFlowFlag:
    """A second objective option for the trainer's parser: ``--plain-flow`` selects the flow loss."""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--plain-flow", action="store_true")

    def objective(self, args: argparse.Namespace) -> BaseObjective | None:
        return FlowObjective() if args.plain_flow else None


def test_the_visual_prompt_flags_select_its_objective_and_only_one_may_be_chosen(
    tmp_path: Path,
) -> None:
    option = VisualPromptOption()
    parser = argparse.ArgumentParser()
    option.add_arguments(parser)
    assert option.objective(parser.parse_args([])) is None  # no flag: the trainer's flow loss
    chosen = option.objective(parser.parse_args(["--visual-prompt", "--grounding-weight", "0.3"]))
    assert chosen == VisualPromptObjective(grounding_weight=0.3)
    argv = ["--tiny", "--dataset", "synthetic:1", "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as exit_info:
        train_base_main([*argv, "--visual-prompt", "--plain-flow"], [option, PlainFlowFlag()])
    assert exit_info.value.code == 2  # a usage error, before anything trains or is written
    assert not (tmp_path / "run").exists()
