"""Training the built-in base by flow matching: ``train_base_main(argv)`` (``cueflow train base``).

Pretraining and fine-tuning are the same loop: fine-tuning starts from ``--init`` (a pretrained
checkpoint) and keeps its normalization unless ``--renormalize``, so both live in one action
space. Language dropout (``--generic-prompt-prob``) replaces the instruction with the sample's
deployment prompt (the target descriptor removed) for that fraction of samples; the feasibility
study found it gives the base a "pick the object" prior that a cue can then disambiguate.

``--visual-prompt`` trains the VP-VLA-style baseline instead (``baselines/visual_prompt.py``):
each sample's cue is drawn into its third-person view as a visual prompt, and an auxiliary
grounding head on the prefix adds ``--grounding-weight`` times its loss.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from torch.utils.data import Dataset

from cueflow_rt.policy.checkpoint import CONFIG, complete_interrupted_write, load_base, save_base
from cueflow_rt.policy.config import BaseConfig, config_from_dict, tiny_base_config
from cueflow_rt.policy.data import Batch, FlowSample, compute_normalization
from cueflow_rt.policy.datasets import parse_dataset_args, resolve_dataset
from cueflow_rt.policy.flow import (
    committed_positions,
    noisy_actions,
    prefix_flow_times,
    sample_prefix_delays,
    sample_training_tau,
    velocity_target,
)
from cueflow_rt.policy.loop import LoopConfig, StepLoss, run_loop
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.tokenizer import WordTokenizer


@dataclass(frozen=True)
class BaseTrainConfig:
    loop: LoopConfig = field(default_factory=lambda: LoopConfig())
    generic_prompt_prob: float = 0.0
    generic_prompt: str | None = None  # for samples without a deploy_instruction
    visual_prompt: bool = False  # the VP-VLA-style baseline: prompt overlay + grounding loss
    grounding_weight: float = 0.1


def choose_instructions(
    batch: Batch, prob: float, generator: torch.Generator, fallback: str | None = None
) -> list[str]:
    """Each sample's instruction, replaced with its deployment prompt with probability ``prob``.

    A sample drawn for replacement that has no ``deploy_instruction`` takes ``fallback``; with
    no fallback either it is an error, not a silent no-op (the feasibility study's adapter
    stayed at 0 % on unseen targets without this replacement)."""
    if prob <= 0:
        return list(batch.instructions)
    draw = torch.rand(batch.size, generator=generator, device=generator.device).tolist()
    out = []
    for u, own, deploy in zip(draw, batch.instructions, batch.deploy_instructions, strict=True):
        if u >= prob:
            out.append(own)
            continue
        generic = deploy if deploy is not None else fallback
        if generic is None:
            raise ValueError(
                "generic-prompt replacement needs each sample's deploy_instruction "
                "(or a fallback prompt); set the probability to 0 to train without it"
            )
        out.append(generic)
    return out


def base_flow_loss(
    model: CueflowVLA,
    tokenizer: WordTokenizer,
    batch: Batch,
    generator: torch.Generator,
    generic_prompt_prob: float = 0.0,
    generic_prompt: str | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    instructions = choose_instructions(batch, generic_prompt_prob, generator, generic_prompt)
    prefix = model.prefix(batch.observation(tokenizer, instructions))
    actions = model.normalize_actions(batch.actions)
    noise = torch.randn(actions.shape, generator=generator, device=actions.device)
    tau = sample_training_tau(batch.size, generator, actions.device)
    weights = model.config.rtc_prefix_delays
    if not weights:
        velocity, _ = model.step(prefix, noisy_actions(actions, noise, tau), tau)
        loss = F.mse_loss(velocity, velocity_target(actions, noise))
        return loss, {"flow": float(loss.detach())}
    delays = sample_prefix_delays(batch.size, weights, generator, actions.device)
    committed = committed_positions(delays, actions.shape[1])
    tau_bh = prefix_flow_times(tau, committed)
    velocity, _ = model.step(prefix, noisy_actions(actions, noise, tau_bh), tau_bh)
    loss = prefix_masked_mse(velocity, velocity_target(actions, noise), committed)
    return loss, {"flow": float(loss.detach()), "prefix_delay": float(delays.float().mean())}


def prefix_masked_mse(
    velocity: torch.Tensor, target: torch.Tensor, committed: torch.Tensor
) -> torch.Tensor:
    """The flow loss over the positions not committed (the prefix is given, not predicted)."""
    keep = (~committed).to(velocity.dtype)[:, :, None]
    squared = (velocity - target) ** 2 * keep
    return squared.sum() / (keep.sum() * velocity.shape[-1]).clamp(min=1.0)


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
) -> CueflowVLA:
    """Train (or resume training) a base; the checkpoint in ``out_dir`` is kept up to date.
    ``rtc_prefix_delays`` (weights of d = 0, 1, ...) trains, or fine-tunes ``init``, with
    committed prefixes (training-time real-time chunking); the checkpoint records them."""
    out = Path(out_dir)
    if out.is_dir():
        complete_interrupted_write(out)  # a kill mid-checkpoint: finish it (or drop it) first
    resuming = resume and (out / CONFIG).exists()
    if resuming:
        model = load_base(out, device)
    elif init is not None:
        model = load_base(init, device)
        if renormalize:
            _set_stats(model, dataset)
    else:
        torch.manual_seed(train_config.loop.seed)
        model = CueflowVLA(model_config).to(device)
        _set_stats(model, dataset)
    if rtc_prefix_delays is not None:
        model.config = replace(model.config, rtc_prefix_delays=tuple(rtc_prefix_delays))
    model.train()
    tokenizer = WordTokenizer(model.config.vocab, model.config.max_tokens)

    def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        return base_flow_loss(
            model,
            tokenizer,
            batch,
            g,
            train_config.generic_prompt_prob,
            train_config.generic_prompt,
        )

    def save(directory: Path) -> object:
        return save_base(directory, model)

    params = list(model.parameters())
    step_loss: StepLoss = loss_fn
    writer: Callable[[Path], object] = save
    if train_config.visual_prompt:
        step_loss, extra, writer = _visual_prompt_parts(
            model, tokenizer, train_config, out, resuming
        )
        params += extra
    run_loop(
        params=params,
        loss_fn=step_loss,
        dataset=dataset,
        cfg=train_config.loop,
        out_dir=out,
        save=writer,
        resume=resuming,
        device=device,
        desc="train base",
        stop_after=stop_after,
    )
    return model.eval()


def _visual_prompt_parts(
    model: CueflowVLA,
    tokenizer: WordTokenizer,
    train_config: BaseTrainConfig,
    out: Path,
    resuming: bool,
) -> tuple[StepLoss, list[torch.nn.Parameter], Callable[[Path], object]]:
    """The VP-VLA-style run's loss, extra parameters (the grounding head) and checkpoint writer
    (the base's weights, the head, and the visual-prompt marker the evaluation checks)."""
    from cueflow_rt.baselines import visual_prompt as vp

    head = vp.load_head(out, model.config) if resuming else vp.GroundingHead(model.config)
    head = head.to(next(model.parameters()).device).train()
    tap = vp.PrefixTap(model)
    style = vp.PromptStyle()

    def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        return vp.visual_prompt_loss(
            model,
            head,
            tap,
            tokenizer,
            batch,
            g,
            grounding_weight=train_config.grounding_weight,
            generic_prompt_prob=train_config.generic_prompt_prob,
            generic_prompt=train_config.generic_prompt,
            style=style,
        )

    def save(directory: Path) -> None:
        save_base(directory, model)
        vp.save_head(directory, head)
        vp.write_marker(directory, style, train_config.grounding_weight)

    return loss_fn, list(head.parameters()), save


def _set_stats(model: CueflowVLA, dataset: Dataset[FlowSample]) -> None:
    s = compute_normalization(dataset)
    model.set_normalization(s.action_mean, s.action_std, s.state_mean, s.state_std)


def add_loop_arguments(parser: argparse.ArgumentParser, defaults: LoopConfig) -> None:
    parser.add_argument("--dataset", required=True, help="'synthetic[:N]' or 'module:factory'")
    parser.add_argument("--dataset-arg", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint directory")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--warmup-steps", type=int, default=defaults.warmup_steps)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--save-every", type=int, default=defaults.save_every)
    parser.add_argument(
        "--no-resume", action="store_true", help="start over even if --out has a run"
    )
    parser.add_argument("--workers", type=int, default=defaults.num_workers, help="data loaders")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--threads", type=int, default=0, help="torch CPU threads (0: torch's default)"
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
    )


def _weights(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as error:
        raise argparse.ArgumentTypeError(
            f"expected numbers separated by commas: {text!r}"
        ) from error


def train_base_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow train base", description=__doc__)
    add_loop_arguments(parser, LoopConfig())
    parser.add_argument("--init", type=Path, help="pretrained checkpoint to fine-tune")
    parser.add_argument("--renormalize", action="store_true")
    parser.add_argument("--generic-prompt-prob", type=float, default=0.0)
    parser.add_argument("--generic-prompt", help="prompt for samples without a deploy_instruction")
    parser.add_argument("--model-config", type=Path, help="JSON of BaseConfig fields to override")
    parser.add_argument("--tiny", action="store_true", help="the tiny test model (smoke runs)")
    parser.add_argument(
        "--visual-prompt",
        action="store_true",
        help="the VP-VLA-style baseline: cue drawn into the image + auxiliary grounding loss",
    )
    parser.add_argument("--grounding-weight", type=float, default=0.1)
    parser.add_argument(
        "--rtc-prefix-delays",
        type=_weights,
        metavar="W0,W1,...",
        help="training-time real-time chunking: weights of the delays d = 0, 1, ... steps (the "
        "first d actions given clean, no loss on them); with --init, fine-tunes that base so",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = json.loads(args.model_config.read_text()) if args.model_config else {}
    model_config = (
        tiny_base_config(**overrides) if args.tiny else config_from_dict(BaseConfig, overrides)
    )
    if args.init is not None:
        model_config = load_base(args.init).config
    dataset = resolve_dataset(args.dataset, model_config, parse_dataset_args(args.dataset_arg))
    train_config = BaseTrainConfig(
        loop=loop_config_from(args, LoopConfig()),
        generic_prompt_prob=args.generic_prompt_prob,
        generic_prompt=args.generic_prompt,
        visual_prompt=args.visual_prompt,
        grounding_weight=args.grounding_weight,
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
            device=args.device,
            rtc_prefix_delays=args.rtc_prefix_delays,
        )
    except KeyboardInterrupt:
        print(f"interrupted; resume with the same command (checkpoint in {args.out})")
        return 130
    print(f"base checkpoint: {args.out}")
    return 0
