"""Training the built-in base by flow matching: ``train_base_main(argv)`` (``cueflow train base``).

Pretraining and fine-tuning are the same loop: fine-tuning starts from ``--init`` (a pretrained
checkpoint) and keeps its normalization unless ``--renormalize``, so both live in one action
space. Language dropout (``--generic-prompt-prob``) replaces the instruction with the sample's
deployment prompt (the target descriptor removed) for that fraction of samples; the feasibility
study found it gives the base a "pick the object" prior that a cue can then disambiguate.

What a run minimizes is a ``BaseObjective`` (``BaseTrainConfig.objective``): the flow loss
(``FlowObjective``, the default) or one plugged in from outside the policy, as the VP-VLA-style
baseline's (``baselines/visual_prompt.py``; ``cueflow train base --visual-prompt`` selects it
through an ``ObjectiveOption``).

Under ``torchrun --nproc_per_node=N`` the same command trains on N processes as one, with
``--batch-size`` the global batch (``policy/distributed.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import torch
from torch.utils.data import Dataset

from cueflow_rt.policy.action_frame import ACTION_FRAMES
from cueflow_rt.policy.augment import ImageAugmentConfig, augment_images
from cueflow_rt.policy.camera_dropout import check_third_person_dropout, dropped_third_person
from cueflow_rt.policy.checkpoint import CONFIG, complete_interrupted_write, load_base, save_base
from cueflow_rt.policy.config import (
    BaseConfig,
    config_from_dict,
    tiny_base_config,
    with_views,
)
from cueflow_rt.policy.data import Batch, FlowSample, compute_normalization
from cueflow_rt.policy.datasets import parse_dataset_args, resolve_dataset
from cueflow_rt.policy.distributed import current_ranks, on_main_rank, process_group
from cueflow_rt.policy.errors import (
    ActionFrameError,
    AugmentConfigError,
    DistributedTrainingError,
    FlowTimeConfigError,
    PrefixDriftError,
    ViewConfigError,
)
from cueflow_rt.policy.flow import check_low_tau_share, check_prefix_drift
from cueflow_rt.policy.flow_loss import base_flow_loss
from cueflow_rt.policy.language_grounding import LanguageGroundingObjective, check_grounding_weight
from cueflow_rt.policy.loop import LoopConfig, StepLoss, run_loop
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.prompt_noise import check_prompt_noise
from cueflow_rt.policy.state_noise import (
    check_state_dropout,
    check_state_noise,
    dropped_state,
    noisy_state,
)
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.weight_average import WeightAverageError, check_decay


@dataclass(frozen=True)
class ObjectiveParts:
    """What one run minimizes: the step loss, parameters of the objective's own (trained beside
    the base's), and the checkpoint writer."""

    loss: StepLoss
    extra_params: list[torch.nn.Parameter]
    save: Callable[[Path], object]


class BaseObjective(Protocol):
    """A loss strategy for the base trainer, built once per run after the model is made or
    loaded (``resuming``: ``out`` already holds the run's checkpoint, the objective's own state
    included)."""

    def parts(
        self,
        model: CueflowVLA,
        tokenizer: WordTokenizer,
        config: BaseTrainConfig,
        out: Path,
        resuming: bool,
    ) -> ObjectiveParts: ...


@dataclass(frozen=True)
class FlowObjective:
    """The base's own objective: the flow loss on the batch as it is."""

    def parts(
        self,
        model: CueflowVLA,
        tokenizer: WordTokenizer,
        config: BaseTrainConfig,
        out: Path,
        resuming: bool,
    ) -> ObjectiveParts:
        tokens = model.config.image_tokens_per_camera

        def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
            batch = training_batch(batch, config, g, tokens)
            return base_flow_loss(
                model,
                tokenizer,
                batch,
                g,
                config.generic_prompt_prob,
                config.generic_prompt,
                config.prompt_noise,
                config.prefix_drift,
                config.low_tau_share,
            )

        def save(directory: Path) -> object:
            return save_base(directory, model)

        return ObjectiveParts(loss_fn, [], save)


class ObjectiveOption(Protocol):
    """Flags of ``cueflow train base`` that select an objective other than the flow loss."""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...

    def objective(self, args: argparse.Namespace) -> BaseObjective | None:
        """The objective the parsed flags ask for; None when they do not select this one."""
        ...


@dataclass(frozen=True)
class BaseTrainConfig:
    loop: LoopConfig = field(default_factory=lambda: LoopConfig())
    generic_prompt_prob: float = 0.0
    generic_prompt: str | None = None  # for samples without a deploy_instruction
    prompt_noise: float = 0.0  # probability of phrasing noise on a sample's prompt
    prefix_drift: float = 0.0  # committed prefixes only: std of their per-step drift (flow.py)
    objective: BaseObjective = field(default_factory=FlowObjective)
    augment: ImageAugmentConfig = field(default_factory=ImageAugmentConfig)  # off by default
    state_noise: float = 0.0  # std (rad) of the noise on the joint-state input (state_noise.py)
    state_dropout: float = 0.0  # probability that a sample's state token is masked out
    low_tau_share: float = 0.0  # share of flow times drawn near the action end (flow.py)
    third_person_dropout: float = 0.0  # probability that a sample's third-person view is masked


def augmented(batch: Batch, config: ImageAugmentConfig, generator: torch.Generator) -> Batch:
    """The batch with its images (and the cue, with the third-person image: image pixels per
    cue cell from the shapes) augmented; the same batch when augmentation is off (no draws from
    the generator either)."""
    if not config.active:
        return batch
    cue_patch = int(batch.images.shape[-1]) // max(int(batch.cue.shape[-1]), 1)
    images, cue = augment_images(batch.images, config, generator, batch.cue, cue_patch)
    return replace(batch, images=images, cue=batch.cue if cue is None else cue)


def training_batch(
    batch: Batch,
    config: BaseTrainConfig,
    generator: torch.Generator,
    tokens_per_camera: int | None = None,
) -> Batch:
    """What a base objective trains on: the batch's images augmented, then its joint state
    made noisy, its state token and third-person view dropped, as ``config`` says
    (``tokens_per_camera``, the model's, is needed for the last one)."""
    batch = noisy_state(augmented(batch, config.augment, generator), config.state_noise, generator)
    batch = dropped_state(batch, config.state_dropout, generator)
    if config.third_person_dropout == 0.0:
        return batch
    if tokens_per_camera is None:
        raise AugmentConfigError("--third-person-dropout needs the model's tokens per camera")
    return dropped_third_person(batch, config.third_person_dropout, tokens_per_camera, generator)


def train_base(
    dataset: Dataset[FlowSample],
    model_config: BaseConfig,
    train_config: BaseTrainConfig,
    out_dir: str | Path,
    *,
    init: str | Path | None = None,
    renormalize: bool = False,
    resume: bool = True,
    device: str = "cpu",
    stop_after: int | None = None,
    rtc_prefix_delays: tuple[float, ...] | None = None,
    views: dict[str, Any] | None = None,
    action_frame: str | None = None,
) -> CueflowVLA:
    """Train (or resume training) a base; the checkpoint in ``out_dir`` is kept up to date.
    ``rtc_prefix_delays`` (weights of d = 0, 1, ...) trains, or fine-tunes ``init``, with
    committed prefixes (training-time real-time chunking); the checkpoint records them.
    ``views`` (``BaseConfig.view_options``) fine-tunes ``init`` into other views.
    ``action_frame`` trains in that frame (``policy/action_frame.py``); fine-tuning ``init``
    into another frame recomputes the action statistics in it."""
    out = Path(out_dir)
    # A kill mid-checkpoint: finish the write (or drop it) first, on rank 0 alone.
    on_main_rank(lambda: out.is_dir() and complete_interrupted_write(out), current_ranks())
    resuming = resume and (out / CONFIG).exists()
    if resuming:
        model = load_base(out, device)
    elif init is not None:
        model = load_base(init, device)
        if action_frame is not None and action_frame != model.config.action_frame:
            model.config = replace(model.config, action_frame=action_frame)
            renormalize = True  # the statistics are the frame's
        if renormalize:
            _set_stats(model, dataset)
    else:
        torch.manual_seed(train_config.loop.seed)
        if action_frame is not None:
            model_config = replace(model_config, action_frame=action_frame)
        model = CueflowVLA(model_config).to(device)
        _set_stats(model, dataset)
    if rtc_prefix_delays is not None:
        model.config = replace(model.config, rtc_prefix_delays=tuple(rtc_prefix_delays))
    if views is not None:
        model.config = with_views(model.config, views)
    model.train()
    tokenizer = WordTokenizer(model.config.vocab, model.config.max_tokens)

    parts = train_config.objective.parts(model, tokenizer, train_config, out, resuming)
    run_loop(
        params=[*model.parameters(), *parts.extra_params],
        loss_fn=parts.loss,
        dataset=dataset,
        cfg=train_config.loop,
        out_dir=out,
        save=parts.save,
        resume=resuming,
        device=device,
        desc="train base",
        stop_after=stop_after,
    )
    return model.eval()


def add_augment_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--random-shift",
        type=int,
        default=0,
        metavar="PX",
        help="training augmentation: pad each image by PX and cut it back at a random offset "
        "(DrQ/RAD; 4 is their choice), per sample and camera; the cue moves with the "
        "third-person image",
    )
    parser.add_argument(
        "--colour-jitter",
        type=float,
        default=0.0,
        help="training augmentation: scale brightness and contrast by up to this fraction",
    )
    parser.add_argument(
        "--channel-swap",
        type=float,
        default=0.0,
        metavar="P",
        help="training augmentation: permute a sample's RGB channels with probability P "
        "(hue-independent grasping, for a cue-steered base)",
    )
    parser.add_argument(
        "--hue-rotation",
        type=float,
        default=0.0,
        metavar="P",
        help="training augmentation: turn a sample's hues by a random angle with probability P "
        "(grey, black and white stay; for a cue-steered base)",
    )


def augment_from_args(args: argparse.Namespace) -> ImageAugmentConfig:
    """The augmentation :func:`add_augment_arguments`' flags ask for (AugmentConfigError)."""
    return ImageAugmentConfig(
        args.random_shift, args.colour_jitter, args.channel_swap, args.hue_rotation
    )


def check_dataset_views(dataset: Dataset[FlowSample], config: BaseConfig) -> None:
    """ViewConfigError when a corpus says it was recorded with other views (workspace crop,
    wrist fit) than the policy will be served with; datasets that do not say pass."""
    recorded = getattr(dataset, "view_options", None)
    if recorded is not None and recorded != config.view_options:
        raise ViewConfigError(
            f"the corpus was recorded with views {recorded}, the policy's are "
            f"{config.view_options}: set the same options in --model-config"
        )


def _set_stats(model: CueflowVLA, dataset: Dataset[FlowSample]) -> None:
    s = compute_normalization(dataset, action_frame=model.config.action_frame)
    model.set_normalization(s.action_mean, s.action_std, s.state_mean, s.state_std)


def add_loop_arguments(parser: argparse.ArgumentParser, defaults: LoopConfig) -> None:
    parser.add_argument("--dataset", required=True, help="'synthetic[:N]' or 'module:factory'")
    parser.add_argument("--dataset-arg", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint directory")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument(
        "--batch-size",
        type=int,
        default=defaults.batch_size,
        help="the global batch: under torchrun each process takes an equal share of it",
    )
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--warmup-steps", type=int, default=defaults.warmup_steps)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--save-every", type=int, default=defaults.save_every)
    parser.add_argument(
        "--no-resume", action="store_true", help="start over even if --out has a run"
    )
    parser.add_argument("--workers", type=int, default=defaults.num_workers, help="data loaders")
    parser.add_argument(
        "--device", default="cpu", help="cpu or cuda (under torchrun: each process's own GPU)"
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="torch CPU threads (0: torch's default)"
    )
    parser.add_argument(
        "--ema",
        type=_decay,
        default=defaults.ema_decay,
        metavar="DECAY",
        help="save an exponential moving average of the weights with this decay (0.999 is "
        "Diffusion Policy's); 0: the last update's weights (policy/weight_average.py)",
    )


def loop_config_from(args: argparse.Namespace, defaults: LoopConfig) -> LoopConfig:
    return replace(
        defaults,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        seed=args.seed,
        save_every=args.save_every,
        num_workers=args.workers,
        ema_decay=args.ema,
    )


def _decay(text: str) -> float:
    try:
        decay = float(text)
        check_decay(decay)
    except ValueError as error:  # WeightAverageError is one
        raise argparse.ArgumentTypeError(str(error)) from error
    return decay


def _weights(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as error:
        raise argparse.ArgumentTypeError(
            f"expected numbers separated by commas: {text!r}"
        ) from error


def check_prefix_drift_for(drift: float, delays: Sequence[float]) -> None:
    """A drift is finite and >= 0, and needs a base trained with committed prefixes."""
    check_prefix_drift(drift)
    if drift > 0 and not delays:
        raise PrefixDriftError("--rtc-prefix-drift needs committed prefixes: "
                                 "--rtc-prefix-delays, or an --init base trained with them")  # fmt: skip


def train_base_main(argv: list[str] | None = None, options: Sequence[ObjectiveOption] = ()) -> int:
    parser = argparse.ArgumentParser(prog="cueflow train base", description=__doc__)
    add_loop_arguments(parser, LoopConfig())
    parser.add_argument("--init", type=Path, help="pretrained checkpoint to fine-tune")
    parser.add_argument("--renormalize", action="store_true")
    parser.add_argument("--generic-prompt-prob", type=float, default=0.0)
    parser.add_argument("--generic-prompt", help="prompt for samples without a deploy_instruction")
    parser.add_argument(
        "--prompt-noise",
        type=float,
        default=0.0,
        help="probability that a sample's prompt gets phrasing noise (policy/prompt_noise.py)",
    )
    parser.add_argument(
        "--language-grounding",
        type=float,
        default=0.0,
        metavar="W",
        help="add W times the auxiliary loss that finds the named bag from the words "
        "(policy/language_grounding.py); 0: the flow loss alone",
    )
    parser.add_argument("--model-config", type=Path, help="JSON of BaseConfig fields to override")
    parser.add_argument("--tiny", action="store_true", help="the tiny test model (smoke runs)")
    parser.add_argument(
        "--rtc-prefix-delays",
        type=_weights,
        metavar="W0,W1,...",
        help="training-time real-time chunking: weights of the delays d = 0, 1, ... steps (the "
        "first d actions given clean, no loss on them); with --init, fine-tunes that base so",
    )
    parser.add_argument(
        "--rtc-prefix-drift",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="committed prefixes drift off the demonstration by a random per-step offset of std "
        "SIGMA (normalized units), the free rows fading back to it (policy/flow.py); 0: clean",
    )
    add_augment_arguments(parser)
    parser.add_argument(
        "--state-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="training augmentation: add Gaussian noise of std SIGMA (rad) to each sample's "
        "joint-state input, the labels clean, so that the base reads the arm off the cameras "
        "(policy/state_noise.py); 0: none",
    )
    parser.add_argument(
        "--state-dropout",
        type=float,
        default=0.0,
        metavar="P",
        help="training augmentation: mask the state token out of the prefix for a fraction P "
        "of the samples, so that they are acted on from the cameras alone "
        "(policy/state_noise.py); 0: none",
    )
    parser.add_argument(
        "--third-person-dropout",
        type=float,
        default=0.0,
        metavar="P",
        help="training augmentation: mask the third-person camera's tokens out of the prefix "
        "for a fraction P of the samples, so that they are acted on from the wrist view "
        "(policy/camera_dropout.py); 0: none",
    )
    parser.add_argument(
        "--action-frame",
        choices=ACTION_FRAMES,
        default=None,
        help="the chunk's frame: absolute joint targets, or delta, the joints relative to the "
        "observation's state (policy/action_frame.py); default: the --init base's, else absolute",
    )
    parser.add_argument(
        "--low-tau-share",
        type=float,
        default=0.0,
        metavar="P",
        help="draw a share P of the training flow times uniformly from the low-noise end "
        "(tau <= 0.2, the last two Euler steps) instead of Beta(1.5, 1) (policy/flow.py); 0: none",
    )
    for option in options:
        option.add_arguments(parser)
    args = parser.parse_args(argv)
    chosen = [o for o in (option.objective(args) for option in options) if o is not None]
    if len(chosen) > 1:
        parser.error("the flags select more than one training objective")
    if args.threads:
        torch.set_num_threads(args.threads)
    with process_group(args.device) as device:
        try:
            return _train_base_command(args, chosen[0] if chosen else FlowObjective(), device)
        except DistributedTrainingError as error:  # every rank raises it; rank 0 says it
            if current_ranks().is_main:
                print(f"cueflow train base: {error}", file=sys.stderr)
            return 2


def _train_base_command(args: argparse.Namespace, objective: BaseObjective, device: str) -> int:
    main_rank = current_ranks().is_main
    overrides = json.loads(args.model_config.read_text()) if args.model_config else {}
    model_config = (
        tiny_base_config(**overrides) if args.tiny else config_from_dict(BaseConfig, overrides)
    )
    try:
        if args.init is not None:  # its weights fix the architecture; views may change
            model_config = with_views(load_base(args.init).config, overrides)
    except ViewConfigError as error:
        if main_rank:
            print(f"cueflow train base: {error}", file=sys.stderr)
        return 2
    dataset = resolve_dataset(args.dataset, model_config, parse_dataset_args(args.dataset_arg))
    try:
        check_grounding_weight(args.language_grounding)
        if args.language_grounding > 0:
            if not isinstance(objective, FlowObjective):
                raise AugmentConfigError("--language-grounding adds to the flow objective only")
            objective = LanguageGroundingObjective(args.language_grounding)
        augment = augment_from_args(args)
        # Another objective builds its own batches (the VP-VLA baseline draws on them).
        own_batches = not isinstance(objective, FlowObjective | LanguageGroundingObjective)
        if augment.active and own_batches:
            raise AugmentConfigError("image augmentation (--random-shift, --colour-jitter, "
                                     "--channel-swap, --hue-rotation) applies to the flow "
                                     "objective only")  # fmt: skip
        check_prompt_noise(args.prompt_noise)
        check_state_noise(args.state_noise)
        if args.state_noise > 0 and own_batches:
            raise AugmentConfigError("--state-noise applies to the flow objective only")
        check_state_dropout(args.state_dropout)
        frame = args.action_frame or model_config.action_frame
        if args.state_dropout > 0 and frame == "delta":
            raise ActionFrameError("--state-dropout hides the state a delta-frame chunk is "
                                   "relative to: use one or the other")  # fmt: skip
        if args.state_dropout > 0 and own_batches:
            raise AugmentConfigError("--state-dropout applies to the flow objective only")
        check_third_person_dropout(args.third_person_dropout)
        if args.third_person_dropout > 0 and own_batches:
            raise AugmentConfigError("--third-person-dropout applies to the flow objective only")
        check_low_tau_share(args.low_tau_share)
        if args.low_tau_share > 0 and own_batches:
            raise AugmentConfigError("--low-tau-share applies to the flow objective only")
        check_prefix_drift_for(
            args.rtc_prefix_drift, args.rtc_prefix_delays or model_config.rtc_prefix_delays
        )
        check_dataset_views(dataset, model_config)
    except (
        ActionFrameError,
        AugmentConfigError,
        FlowTimeConfigError,
        PrefixDriftError,
        ViewConfigError,
    ) as error:
        if main_rank:
            print(f"cueflow train base: {error}", file=sys.stderr)
        return 2
    train_config = BaseTrainConfig(
        loop=loop_config_from(args, LoopConfig()),
        generic_prompt_prob=args.generic_prompt_prob,
        generic_prompt=args.generic_prompt,
        prompt_noise=args.prompt_noise,
        prefix_drift=args.rtc_prefix_drift,
        objective=objective,
        augment=augment,
        state_noise=args.state_noise,
        state_dropout=args.state_dropout,
        low_tau_share=args.low_tau_share,
        third_person_dropout=args.third_person_dropout,
    )
    try:
        train_base(
            dataset,
            model_config,
            train_config,
            args.out,
            init=args.init,
            renormalize=args.renormalize,
            resume=not args.no_resume,
            device=device,
            rtc_prefix_delays=args.rtc_prefix_delays,
            views=model_config.view_options if args.init is not None else None,
            action_frame=args.action_frame,
        )
    except KeyboardInterrupt:
        if main_rank:
            print(f"interrupted; resume with the same command (checkpoint in {args.out})")
        return 130
    except WeightAverageError as error:
        if main_rank:
            print(f"cueflow train base: {error}", file=sys.stderr)
        return 2
    if main_rank:
        print(f"base checkpoint: {args.out}")
    return 0
