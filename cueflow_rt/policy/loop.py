"""The training loop shared by the base and the adapter: deterministic batches, progress bar,
periodic checkpoints, resume after an interruption.

Everything random in a step (batch order, flow time, noise, dropout) derives from the run's seed
and the step index alone (and, under torchrun, the rank: ``policy/distributed.py``), so a run
resumed from its last checkpoint continues exactly as an uninterrupted one would (a test checks
the weights bit for bit): the step counter is the whole of the RNG state to carry over.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from cueflow_rt.policy.checkpoint import checkpoint_unit, load_train_state, save_train_state
from cueflow_rt.policy.data import Batch, FlowSample, collate_samples
from cueflow_rt.policy.distributed import (
    Ranks,
    check_same_on_all_ranks,
    check_shardable,
    current_ranks,
    data_parallel_loss,
    shard,
    wait_for_all,
)
from cueflow_rt.policy.weight_average import ONLINE_WEIGHTS, WeightAverage, check_resumable

StepLoss = Callable[[Batch, torch.Generator], tuple[torch.Tensor, dict[str, float]]]


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    steps: int = 20_000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    grad_clip: float = 1.0
    seed: int = 0
    save_every: int = 1000
    num_workers: int = 0  # DataLoader worker processes; batches are the same for any number
    ema_decay: float = 0.0  # > 0: the checkpoint holds an average of the weights (weight_average)


def batch_indices(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Indices of the batch at ``step``: one seeded permutation per epoch, last partial batch
    dropped (a dataset smaller than a batch gives its whole permutation)."""
    per_epoch = max(1, n // batch_size)
    epoch, i = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return perm[i * batch_size : (i + 1) * batch_size]


def step_generator(
    seed: int, step: int, device: torch.device | str = "cpu", rank: int = 0
) -> torch.Generator:
    """The generator of a step's noise. Each rank of a distributed run draws its own; rank 0's
    is the one a single process uses."""
    key = [seed, step, 7] if rank == 0 else [seed, step, 7, rank]
    g = torch.Generator(device=device)
    g.manual_seed(int(np.random.default_rng(key).integers(2**62)))
    return g


def learning_rate(cfg: LoopConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to 10 %."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


class StepBatchSampler(Sampler[list[int]]):
    """The batches of steps ``start`` .. ``cfg.steps - 1``, as :func:`batch_indices` draws them;
    under torchrun, this rank's shard of each (``cfg.batch_size`` is the global batch)."""

    def __init__(self, n: int, cfg: LoopConfig, start: int, ranks: Ranks | None = None) -> None:
        self.n, self.cfg, self.start = n, cfg, start
        self.ranks = ranks or Ranks()

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.cfg.steps):
            indices = batch_indices(self.n, self.cfg.batch_size, self.cfg.seed, step)
            yield shard(indices, self.ranks).tolist()

    def __len__(self) -> int:
        return max(0, self.cfg.steps - self.start)


def iterate_batches(
    dataset: Dataset[FlowSample], cfg: LoopConfig, start: int, ranks: Ranks | None = None
) -> Iterator[tuple[int, Batch]]:
    """(step, batch) from ``start``; with workers, samples load in parallel, in the same order."""
    n = len(dataset)  # type: ignore[arg-type]
    loader: DataLoader[FlowSample] = DataLoader(
        dataset,
        batch_sampler=StepBatchSampler(n, cfg, start, ranks),
        collate_fn=collate_samples,
        num_workers=cfg.num_workers,
    )
    yield from enumerate(loader, start=start)


def run_loop(
    *,
    params: list[torch.nn.Parameter],
    loss_fn: StepLoss,
    dataset: Dataset[FlowSample],
    cfg: LoopConfig,
    out_dir: Path,
    save: Callable[[Path], object],
    resume: bool,
    device: torch.device | str = "cpu",
    desc: str = "train",
    stop_after: int | None = None,
) -> int:
    """Train to ``cfg.steps`` (or stop after ``stop_after`` steps of this call, which tests use
    to simulate an interruption); returns the step reached. The caller has loaded the weights of
    ``out_dir`` when resuming; this loads the optimizer and step from its train state.

    Under torchrun (a process group joined: ``policy/distributed.py``) every rank runs this on
    its shard of each batch, the gradients averaged by DDP; rank 0 alone writes and reports."""
    ranks = current_ranks()
    check_shardable(cfg.batch_size, len(dataset), ranks)  # type: ignore[arg-type]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    average = WeightAverage(params, cfg.ema_decay) if cfg.ema_decay > 0 else None
    start = 0
    state = load_train_state(out_dir) if resume else None
    if state is not None:
        check_resumable(average, state)
        optimizer.load_state_dict(state["optimizer"])
        start = int(state["step"])
        if average is not None:
            average.resume(state[ONLINE_WEIGHTS])
    check_same_on_all_ranks("step to resume from", start, ranks)

    if resume and state is None and ranks.is_main:
        log.warning(
            "%s holds weights but no train state: training restarts at step 0 from them", out_dir
        )

    def checkpoint(step: int) -> None:
        if not ranks.is_main:
            return  # the ranks' weights and optimizers are the same: one copy is written
        train_state = {"optimizer": optimizer.state_dict(), "step": step}
        if average is not None:
            train_state[ONLINE_WEIGHTS] = average.online()
        with checkpoint_unit(out_dir, step=step):  # weights, config and train state together
            with average.applied() if average is not None else nullcontext():
                save(out_dir)  # the average, where there is one: what a server loads
            save_train_state(out_dir, train_state)

    step_loss = data_parallel_loss(params, loss_fn, ranks)
    done = start  # steps whose optimizer update has been applied
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=desc,
        dynamic_ncols=True,
        mininterval=1.0,
        disable=not ranks.is_main,
    )
    last_log = 0.0
    try:
        for step, batch in iterate_batches(dataset, cfg, start, ranks):
            if stop_after is not None and step - start >= stop_after:
                break
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(cfg, step)
            generator = step_generator(cfg.seed, step, device, ranks.rank)
            loss, metrics = step_loss(batch.to(device), generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            done = step + 1
            if average is not None:
                average.update(done)
            bar.update(1)
            if time.monotonic() - last_log > 1.0:
                bar.set_postfix({k: f"{v:.4g}" for k, v in metrics.items()})
                last_log = time.monotonic()
            if done % cfg.save_every == 0:
                checkpoint(done)
    except KeyboardInterrupt:
        bar.close()
        checkpoint(done)
        raise
    bar.close()
    checkpoint(done)
    if average is not None:
        average.copy_into_params()  # the caller gets the weights the checkpoint holds
    wait_for_all(ranks)  # no rank returns before the checkpoint is on disk
    return done
