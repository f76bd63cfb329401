"""Training the cue adapter on a frozen base: ``train_adapter_main(argv)``
(``cueflow train adapter``).

The base is loaded, frozen (``requires_grad_(False)``, eval mode) and only ever called under
no_grad; the optimizer holds the adapter's parameters alone. Switches that make the adapter
follow the cue rather than the language (docs/design.md, "Training the adapter"), each
measured in the ablation table:

- ``generic_prompt_prob``: condition the base on the sample's deployment prompt (the
  standardized command without the target descriptor) for this fraction of samples. Without
  it the feasibility study's adapter stayed at 0 % on unseen targets; 0.5 is its setting.
- ``swap_prob``: the paper's nearest-neighbour swap - sample i keeps its observation but takes
  the cue and actions of its nearest neighbour (robot state) with a different target.
- ``visual_mask_prob``: drop each image token of the base's prefix with this probability; the
  cue is never masked.
- ``state_noise``: Gaussian noise (rad) on each sample's joint-state input, the labels clean,
  as in base training (``policy/state_noise.py``): the adapter then learns to steer from states
  near a demonstration, which is where a closed-loop rollout is.
- ``prefix_delays`` (``--committed-prefixes``): on a base trained with committed prefixes, each
  sample's first d positions are given clean with flow time 0, d drawn from the base's delay
  weights, and L_flow skips them: the features the adapter reads are then the ones the trained
  real-time mode produces.
- counterfactual demonstrations come from the dataset (the simulator writes them).

``--base lerobot:DIR`` (alias ``--policy``) steers a LeRobot flow policy instead of the
built-in base: ``DIR`` is a pretrained policy directory (SmolVLA, pi0, or the CPU stand-in,
see ``policy/lerobot_flow.py``), and ``--dataset lerobot:ROOT`` reads a LeRobot-format dataset
(v3.0 / v2.1) with a cue per episode (``policy/lerobot_dataset.py``; ``lerobot:A,B`` reads
several as one, e.g. a fine-tuning set and its counterfactuals). Visual masking then drops
whole cameras, and the base's action space is the policy's normalized, padded one.

Under ``torchrun --nproc_per_node=N`` it trains on N processes as one (``policy/distributed.py``);
the contrastive negatives and the nearest-neighbour swaps then come from each rank's own share
of the batch.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import torch
from torch.utils.data import ConcatDataset, Dataset

from cueflow_rt._rust import CueflowError
from cueflow_rt.policy.augment import ImageAugmentConfig
from cueflow_rt.policy.checkpoint import (
    CONFIG,
    WEIGHTS,
    complete_interrupted_write,
    file_sha256,
    load_base,
    write_file,
)
from cueflow_rt.policy.data import Batch, FlowSample
from cueflow_rt.policy.datasets import parse_dataset_args, resolve_dataset
from cueflow_rt.policy.distributed import current_ranks, on_main_rank, process_group
from cueflow_rt.policy.errors import AugmentConfigError, DistributedTrainingError, ViewConfigError
from cueflow_rt.policy.flow import (
    noisy_actions,
    sample_committed_prefix,
    sample_training_tau,
    velocity_target,
)
from cueflow_rt.policy.flow_loss import choose_instructions
from cueflow_rt.policy.lerobot_flow import TextTokenizer
from cueflow_rt.policy.loop import LoopConfig, run_loop
from cueflow_rt.policy.protocol import FlowPolicy, Observation
from cueflow_rt.policy.state_noise import check_state_noise, noisy_state
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import (
    add_augment_arguments,
    add_loop_arguments,
    augment_from_args,
    augmented,
    check_dataset_views,
    loop_config_from,
)
from cueflow_rt.policy.weight_average import WeightAverageError
from cueflow_rt.steer.adapter import CueAdapter, load_adapter, save_adapter
from cueflow_rt.steer.config import AdapterConfig, ModulationForm
from cueflow_rt.steer.losses import same_target_mask
from cueflow_rt.steer.objective import ContrastiveConfig, LossWeights, adapter_objective
from cueflow_rt.steer.shifts import check_shift_magnitudes

BASE_REF = "base_ref.json"
LEROBOT_PREFIX = "lerobot:"  # --base lerobot:DIR, --dataset lerobot:ROOT


class TrainablePolicy(FlowPolicy[Any], Protocol):
    """What adapter training needs beyond ``FlowPolicy``: the map into its action space."""

    def normalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor: ...


@dataclass(frozen=True)
class AdapterTrainConfig:
    loop: LoopConfig = field(
        default_factory=lambda: LoopConfig(steps=15_000, batch_size=64, lr=1e-3, warmup_steps=300)
    )
    weights: LossWeights = field(default_factory=lambda: LossWeights())
    contrastive: ContrastiveConfig = field(default_factory=lambda: ContrastiveConfig())
    generic_prompt_prob: float = 0.5
    generic_prompt: str | None = None  # for samples without a deploy_instruction
    swap_prob: float = 0.0
    visual_mask_prob: float = 0.0
    # Random shift and colour jitter of the images (policy/augment.py), the cue shifted with the
    # third-person image so cue and pixels stay aligned; off by default.
    augment: ImageAugmentConfig = field(default_factory=ImageAugmentConfig)
    state_noise: float = 0.0  # std (rad) of the noise on the joint-state input (state_noise.py)
    # Weights of the committed-prefix delays d = 0, 1, ... (the base's rtc_prefix_delays); empty:
    # every position is sampled, as plain sampling does.
    prefix_delays: tuple[float, ...] = ()


def nearest_neighbour_swap(
    batch: Batch, prob: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(cue, actions, episode) with a fraction ``prob`` of samples taking those of their nearest
    neighbour by robot state among the samples with a different target (kept when none)."""
    cue, actions, episode = batch.cue, batch.actions, batch.episode
    if prob <= 0 or batch.size < 2:
        return cue, actions, episode
    distance = torch.cdist(batch.state, batch.state)
    same = same_target_mask(cue, episode) | torch.eye(
        batch.size, dtype=torch.bool, device=cue.device
    )
    distance = distance.masked_fill(same, float("inf"))
    nearest = distance.argmin(dim=1)
    has_other = torch.isfinite(distance.min(dim=1).values)
    draw = torch.rand(batch.size, generator=generator, device=generator.device).to(cue.device)
    swap = (draw < prob) & has_other
    source = torch.where(swap, nearest, torch.arange(batch.size, device=cue.device))
    return cue[source], actions[source], episode[source]


def adapter_batch_loss(
    base: TrainablePolicy,
    adapter: CueAdapter,
    tokenizer: TextTokenizer,
    batch: Batch,
    generator: torch.Generator,
    config: AdapterTrainConfig,
    num_visual_tokens: int,
) -> tuple[torch.Tensor, dict[str, float]]:
    instructions = choose_instructions(
        batch, config.generic_prompt_prob, generator, config.generic_prompt
    )
    cue, actions, episode = nearest_neighbour_swap(batch, config.swap_prob, generator)
    keep = None
    if config.visual_mask_prob > 0:
        u = torch.rand(batch.size, num_visual_tokens, generator=generator, device=generator.device)
        keep = (u >= config.visual_mask_prob).to(batch.state.device)
    tokens, token_mask = tokenizer(instructions)
    device = batch.state.device
    obs = Observation(batch.images, batch.state, tokens.to(device), token_mask.to(device), keep)
    with torch.no_grad():
        prefix = base.encode_prefix(obs)
        a = base.normalize_actions(actions, batch.state)
        noise = torch.randn(a.shape, generator=generator, device=a.device)
        tau = sample_training_tau(batch.size, generator, a.device)
        committed = None
        base_tau = tau
        if config.prefix_delays:  # as the trained real-time mode samples: a clean prefix, tau 0
            _, committed, base_tau = sample_committed_prefix(
                tau, config.prefix_delays, a.shape[1], generator
            )
        velocity, feature = base.step(prefix, noisy_actions(a, noise, base_tau), base_tau)
    return adapter_objective(
        adapter,
        velocity=velocity,
        feature=feature,
        tau=tau,
        target=velocity_target(a, noise),
        cue=cue,
        episode=episode,
        weights=config.weights,
        contrastive=config.contrastive,
        generator=generator,
        committed=committed,
    )


def freeze(module: torch.nn.Module) -> None:
    module.requires_grad_(False)
    module.eval()


def train_adapter(
    dataset: Dataset[FlowSample],
    base: TrainablePolicy,
    tokenizer: TextTokenizer,
    adapter_config: AdapterConfig,
    train_config: AdapterTrainConfig,
    out_dir: str | Path,
    *,
    num_visual_tokens: int,
    resume: bool = True,
    device: str = "cpu",
    stop_after: int | None = None,
) -> CueAdapter:
    out = Path(out_dir)
    if isinstance(base, torch.nn.Module):
        freeze(base)
    # A kill mid-checkpoint: finish the write (or drop it) first, on rank 0 alone.
    on_main_rank(lambda: out.is_dir() and complete_interrupted_write(out), current_ranks())
    resuming = resume and (out / CONFIG).exists()
    if resuming:
        adapter = load_adapter(out, device)
    else:
        torch.manual_seed(train_config.loop.seed)
        adapter = CueAdapter(adapter_config).to(device)
    adapter.train()

    def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        batch = noisy_state(augmented(batch, train_config.augment, g), train_config.state_noise, g)
        return adapter_batch_loss(
            base, adapter, tokenizer, batch, g, train_config, num_visual_tokens
        )

    run_loop(
        params=list(adapter.parameters()),
        loss_fn=loss_fn,
        dataset=dataset,
        cfg=train_config.loop,
        out_dir=out,
        save=lambda d: save_adapter(d, adapter),
        resume=resuming,
        device=device,
        desc="train adapter",
        stop_after=stop_after,
    )
    return adapter.eval()


def dataset_cue_format(dataset: object) -> str:
    """The format of the training set's cues (``DemoDataset.cue_format``, set by
    ``--dataset-arg cue_format=...``); a dataset that does not say is gaussian."""
    return str(getattr(dataset, "cue_format", "gaussian"))


class BaseMismatchError(CueflowError, ValueError):
    """Resuming an adapter on a base other than the one it was trained on."""


def record_base(out: Path, base: str, sha256: str, *, resuming: bool, allow_change: bool) -> None:
    """Writes ``base_ref.json``: which base the adapter in ``out`` steers (an adapter is
    meaningless on another base's features). Resuming on a base whose weights differ from the
    recorded ones is refused unless ``allow_change``; then the record keeps the earlier bases
    under ``previous``, so what the adapter was trained on is never lost."""
    path = out / BASE_REF
    recorded = json.loads(path.read_text()) if resuming and path.exists() else None
    if recorded is None:
        ref: dict[str, Any] = {"base": base, "sha256": sha256}
    elif recorded["sha256"] == sha256:
        return  # the same weights (wherever they are now): the record stands
    elif not allow_change:
        raise BaseMismatchError(
            f"{out} was trained on {recorded['base']} (sha256 {recorded['sha256'][:12]}...), "
            f"but {base} has other weights (sha256 {sha256[:12]}...): pass --allow-base-change "
            "to resume on it anyway, or --no-resume to start over"
        )
    else:
        earlier = {"base": recorded["base"], "sha256": recorded["sha256"]}
        ref = {"base": base, "sha256": sha256, "previous": [*recorded.get("previous", []), earlier]}
    text = json.dumps(ref, indent=2) + "\n"
    write_file(out, BASE_REF, lambda tmp: tmp.write_text(text))


def train_adapter_main(argv: list[str] | None = None) -> int:
    defaults = AdapterTrainConfig()
    parser = argparse.ArgumentParser(prog="cueflow train adapter", description=__doc__)
    add_loop_arguments(parser, defaults.loop)
    parser.add_argument(
        "--base",
        "--policy",
        dest="base",
        required=True,
        help="the frozen base's checkpoint, or lerobot:DIR for a pretrained LeRobot flow policy",
    )
    parser.add_argument("--modulation", choices=["per_dim", "per_position"], default="per_dim")
    parser.add_argument("--lambda-sp", type=float, default=defaults.weights.sp)
    parser.add_argument("--lambda-res", type=float, default=defaults.weights.res)
    parser.add_argument("--lambda-reg", type=float, default=defaults.weights.reg)
    parser.add_argument("--temperature", type=float, default=defaults.contrastive.temperature)
    parser.add_argument(
        "--shift-negatives", type=int, default=defaults.contrastive.num_shift_negatives
    )
    parser.add_argument(
        "--shift-magnitudes",
        type=float,
        nargs="+",
        default=list(defaults.contrastive.shift_magnitudes),
        metavar="PATCHES",
        help="the signed shifts of each axis of a spatial-shift negative, in patches; fractions "
        "are interpolated (default: the paper's 3 4 5 6 7)",
    )
    parser.add_argument("--generic-prompt-prob", type=float, default=defaults.generic_prompt_prob)
    parser.add_argument("--generic-prompt", help="prompt for samples without a deploy_instruction")
    parser.add_argument("--swap-prob", type=float, default=defaults.swap_prob)
    parser.add_argument("--visual-mask-prob", type=float, default=defaults.visual_mask_prob)
    add_augment_arguments(parser)
    parser.add_argument(
        "--state-noise",
        type=float,
        default=defaults.state_noise,
        metavar="SIGMA",
        help="add Gaussian noise of std SIGMA (rad) to each sample's joint-state input, as "
        "`cueflow train base --state-noise` does, so that the adapter learns to steer from the "
        "states near a demonstration, not only on it (built-in bases; 0: none)",
    )
    parser.add_argument(
        "--committed-prefixes",
        action="store_true",
        help="train as the trained real-time mode samples: each sample's first d positions "
        "given clean, d drawn from the base's rtc_prefix_delays (a built-in base trained with "
        "committed prefixes), and L_flow on the other positions",
    )
    parser.add_argument(
        "--allow-base-change",
        action="store_true",
        help="resume on a base whose weights differ from the one the adapter was trained on",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    with process_group(args.device) as device:
        try:
            return _train_adapter_command(args, defaults, device)
        except DistributedTrainingError as error:  # every rank raises it; rank 0 says it
            if current_ranks().is_main:
                print(f"cueflow train adapter: {error}", file=sys.stderr)
            return 2


def _train_adapter_command(
    args: argparse.Namespace, defaults: AdapterTrainConfig, device: str
) -> int:
    ranks = current_ranks()
    modulation: ModulationForm = args.modulation
    try:
        augment = augment_from_args(args)
        check_state_noise(args.state_noise)
        check_shift_magnitudes(tuple(args.shift_magnitudes))
        if args.state_noise > 0 and args.base.startswith(LEROBOT_PREFIX):
            # A LeRobot policy's state need not start with six joint angles in radians.
            raise AugmentConfigError("--state-noise applies to built-in bases only")
        if args.committed_prefixes and args.base.startswith(LEROBOT_PREFIX):
            raise AugmentConfigError("--committed-prefixes needs a built-in base trained with them")
    except AugmentConfigError as error:
        if ranks.is_main:
            print(f"cueflow train adapter: {error}", file=sys.stderr)
        return 2
    train_config = AdapterTrainConfig(
        loop=loop_config_from(args, defaults.loop),
        weights=LossWeights(args.lambda_sp, args.lambda_res, args.lambda_reg),
        contrastive=replace(
            defaults.contrastive,
            temperature=args.temperature,
            num_shift_negatives=args.shift_negatives,
            shift_magnitudes=tuple(args.shift_magnitudes),
        ),
        generic_prompt_prob=args.generic_prompt_prob,
        generic_prompt=args.generic_prompt,
        swap_prob=args.swap_prob,
        visual_mask_prob=args.visual_mask_prob,
        augment=augment,
        state_noise=args.state_noise,
    )
    base: TrainablePolicy
    tokenizer: TextTokenizer
    if args.base.startswith(LEROBOT_PREFIX):
        base_dir = Path(args.base[len(LEROBOT_PREFIX) :])
        dataset, base, tokenizer, num_visual_tokens, weights = _lerobot_inputs(
            args, base_dir, device
        )
        cue_grid = tuple(int(n) for n in dataset[0]["cue"].shape)
        adapter_config = AdapterConfig.for_policy(
            base.spec, (cue_grid[0], cue_grid[1]), modulation, dataset_cue_format(dataset)
        )
    else:
        base_dir = Path(args.base)
        builtin = load_base(base_dir, device)
        bc = builtin.config
        dataset = resolve_dataset(args.dataset, bc, parse_dataset_args(args.dataset_arg))
        try:
            check_dataset_views(dataset, bc)  # the cue must sit where the base sees the bag
            if args.committed_prefixes:
                if not bc.rtc_prefix_delays:
                    raise AugmentConfigError(
                        f"--committed-prefixes: {base_dir} was trained without committed "
                        "prefixes (its config has no rtc_prefix_delays)"
                    )
                train_config = replace(train_config, prefix_delays=bc.rtc_prefix_delays)
        except (ViewConfigError, AugmentConfigError) as error:
            if ranks.is_main:
                print(f"cueflow train adapter: {error}", file=sys.stderr)
            return 2
        adapter_config = AdapterConfig.for_policy(
            builtin.spec, bc.cue_grid, modulation, dataset_cue_format(dataset)
        )
        base, tokenizer, num_visual_tokens = (
            builtin,
            WordTokenizer(bc.vocab, bc.max_tokens),
            bc.num_visual_tokens,
        )
        weights = base_dir / WEIGHTS
    args.out.mkdir(parents=True, exist_ok=True)
    on_main_rank(lambda: complete_interrupted_write(args.out), ranks)
    resuming = not args.no_resume and (args.out / CONFIG).exists()
    sha256 = file_sha256(weights)
    try:
        on_main_rank(lambda: record_base(args.out, str(args.base), sha256, resuming=resuming,
                                         allow_change=args.allow_base_change), ranks)  # fmt: skip
    except BaseMismatchError as error:
        if ranks.is_main:
            print(f"cueflow train adapter: {error}", file=sys.stderr)
        return 2
    try:
        train_adapter(
            dataset,
            base,
            tokenizer,
            adapter_config,
            train_config,
            args.out,
            num_visual_tokens=num_visual_tokens,
            resume=not args.no_resume,
            device=device,
        )
    except KeyboardInterrupt:
        if ranks.is_main:
            print(f"interrupted; resume with the same command (checkpoint in {args.out})")
        return 130
    except WeightAverageError as error:
        if ranks.is_main:
            print(f"cueflow train adapter: {error}", file=sys.stderr)
        return 2
    if ranks.is_main:
        print(f"adapter checkpoint: {args.out}")
    return 0


def _lerobot_inputs(
    args: argparse.Namespace, base_dir: Path, device: str
) -> tuple[Dataset[FlowSample], TrainablePolicy, TextTokenizer, int, Path]:
    """(dataset, wrapped policy, its tokenizer, cameras, weights file) for ``--base lerobot:DIR``.

    ``--dataset lerobot:ROOT`` reads a LeRobot-format dataset with the policy's chunk size as
    the horizon, ``lerobot:ROOT1,ROOT2`` several of them as one (``--dataset-arg cues=PATH`` / ``image_size=N`` pass through); any other spec
    resolves as usual (``module:factory``)."""
    # Only a LeRobot base needs them (the dataset reader needs pyarrow, the lerobot extra).
    from cueflow_rt.policy.lerobot_dataset import LeRobotFormatDataset, camera_features, read_info
    from cueflow_rt.policy.lerobot_flow import (
        load_lerobot_policy,
        match_cameras,
        policy_camera_keys,
        stats_from_json,
    )

    extra = parse_dataset_args(args.dataset_arg)
    config = json.loads((base_dir / CONFIG).read_text())
    if not args.dataset.startswith(LEROBOT_PREFIX):
        raise ValueError(
            "--base lerobot:DIR trains on a LeRobot-format dataset: --dataset lerobot:ROOT"
        )
    size = extra.get("image_size")
    roots = [r for r in args.dataset[len(LEROBOT_PREFIX) :].split(",") if r]
    if len(roots) > 1 and extra.get("cues"):
        raise ValueError("--dataset-arg cues=PATH names one dataset's cues: give one root")
    parts = []
    for root in roots:
        # Each dataset's cameras are fed in the policy's image_features order, matched by key.
        cameras = match_cameras(policy_camera_keys(config), camera_features(read_info(root)))
        parts.append(
            LeRobotFormatDataset(
                root,
                horizon=int(config["chunk_size"]),
                cues=extra.get("cues") or None,
                camera_keys=list(cameras),
                image_size=int(size) if size else None,
            )
        )
    # The first dataset's statistics: used only where the policy saved no normalizer.
    loaded = load_lerobot_policy(base_dir, device, stats_from_json(parts[0].stats()))
    dataset: Dataset[FlowSample] = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    return dataset, loaded.policy, loaded.tokenizer, loaded.num_cameras, loaded.weights
