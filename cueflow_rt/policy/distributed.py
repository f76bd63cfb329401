"""Training across processes: ``torchrun --nproc_per_node=N cueflow train base|adapter ...``.

torchrun starts one process per GPU (or per CPU worker) and tells each its place through the
environment (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``). A
trainer started so joins torch.distributed's process group (:func:`process_group`: nccl when it
trains on CUDA, gloo on the CPU), and the shared loop (``policy/loop.py``) then

- wraps the step's loss in ``DistributedDataParallel`` (:func:`data_parallel_loss`), which
  averages the gradients of every rank in the backward pass;
- splits each step's batch (``--batch-size`` is the *global* batch) into equal, contiguous
  shards, one per rank (:func:`shard`): the ranks together see the batch one process would;
- draws each rank's noise from its own generator, seeded from (seed, step, rank)
  (``loop.step_generator``; rank 0 draws what one process would);
- writes checkpoints and shows its progress bar on rank 0 only; on resume every rank loads the
  same checkpoint (the directory must be one every rank reads: a shared filesystem when the
  ranks are on several machines) and the ranks check they resume at the same step.

Without torchrun's variables nothing here does anything: one process trains as it always did.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from cueflow_rt.policy.errors import DistributedTrainingError

T = TypeVar("T")


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes (one process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    joined: bool = False  # inside a torch.distributed process group

    @property
    def is_main(self) -> bool:
        """The rank that writes checkpoints, logs and the progress bar."""
        return self.rank == 0


def launched_by_torchrun(environ: Mapping[str, str] | None = None) -> bool:
    """torchrun (``python -m torch.distributed.run``) sets both for each process it starts."""
    env = os.environ if environ is None else environ
    return "WORLD_SIZE" in env and "LOCAL_RANK" in env


def current_ranks() -> Ranks:
    if not (dist.is_available() and dist.is_initialized()):
        return Ranks()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return Ranks(dist.get_rank(), dist.get_world_size(), local, joined=True)


def rank_device(device: str, local_rank: int) -> str:
    """The device a rank trains on: a CUDA device becomes this rank's GPU (``cuda:LOCAL_RANK``,
    one GPU per process, as ``--nproc_per_node`` counts them); anything else is kept."""
    return f"cuda:{local_rank}" if torch.device(device).type == "cuda" else device


def backend_for(device: str) -> str:
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


@contextlib.contextmanager
def process_group(device: str) -> Iterator[str]:
    """Yields the device this process trains on. Launched by torchrun, it joins the process
    group for the block (and leaves it after); a group the caller already joined is used as it
    is and left open; without torchrun it yields ``device`` and does nothing."""
    if dist.is_available() and dist.is_initialized():
        yield rank_device(device, current_ranks().local_rank)
        return
    if not launched_by_torchrun():
        yield device
        return
    local = int(os.environ["LOCAL_RANK"])
    mine = rank_device(device, local)
    if torch.device(mine).type == "cuda":
        torch.cuda.set_device(mine)  # nccl's collectives run on the current device
    dist.init_process_group(backend=backend_for(mine))
    try:
        yield mine
    finally:
        dist.destroy_process_group()


def shard(indices: np.ndarray, ranks: Ranks) -> np.ndarray:
    """Rank ``r``'s part of a step's global batch: its ``r``-th of ``world_size`` equal,
    contiguous slices (:func:`check_shardable` has made them equal)."""
    per_rank = len(indices) // ranks.world_size
    return indices[ranks.rank * per_rank : (ranks.rank + 1) * per_rank]


def check_shardable(batch_size: int, dataset_size: int, ranks: Ranks) -> None:
    """Raises :class:`DistributedTrainingError` unless each step's batch (``batch_size``, or
    the whole dataset when it is smaller) splits into equal shards of at least one sample:
    DDP averages the ranks' gradients with equal weights, which is the global batch's mean
    gradient only when every rank holds as many samples."""
    global_batch = min(batch_size, dataset_size)
    if ranks.world_size == 1 or (global_batch % ranks.world_size == 0 and global_batch > 0):
        return
    raise DistributedTrainingError(
        f"a global batch of {global_batch} samples (--batch-size {batch_size}, "
        f"{dataset_size} in the dataset) does not split evenly across {ranks.world_size} "
        "processes: make --batch-size a multiple of the process count"
    )


class _StepLossModule(nn.Module):
    """The step's loss as a module whose parameters are the trained ones, so that DDP can wrap
    it: DDP averages, in the backward pass, the gradients of the parameters of the module it
    wraps, for a loss computed through that module's forward."""

    def __init__(
        self,
        params: Sequence[nn.Parameter],
        loss_fn: Callable[..., tuple[torch.Tensor, dict[str, float]]],
    ) -> None:
        super().__init__()
        self.trained = nn.ParameterList(params)  # the same tensors, registered, not copied
        self.loss_fn = loss_fn

    def forward(self, *args: Any) -> tuple[torch.Tensor, dict[str, float]]:
        return self.loss_fn(*args)


def data_parallel_loss(
    params: Sequence[nn.Parameter],
    loss_fn: Callable[..., tuple[torch.Tensor, dict[str, float]]],
    ranks: Ranks,
) -> Callable[..., tuple[torch.Tensor, dict[str, float]]]:
    """``loss_fn`` itself for one process; in a process group, the same loss through DDP, whose
    backward leaves every rank the mean of the ranks' gradients. Wrapping broadcasts rank 0's
    parameters to the others, so all ranks start from the same weights."""
    if not ranks.joined:
        return loss_fn
    module = _StepLossModule(params, loss_fn)
    # Parameters of the objective may sit out a step (a loss term switched off): DDP must not
    # wait for their gradients.
    ddp = DistributedDataParallel(module, device_ids=None, find_unused_parameters=True)
    return ddp


def on_main_rank(action: Callable[[], T], ranks: Ranks) -> T:
    """Runs ``action`` on rank 0 only (a write to the shared checkpoint directory) while the
    other ranks wait; its result, or the error it raised, is every rank's."""
    if not ranks.joined:
        return action()
    outcome: list[Any] = [None, None]
    if ranks.is_main:
        try:
            outcome = [action(), None]
        except Exception as error:  # raised on every rank below, not lost on rank 0
            outcome = [None, error]
    dist.broadcast_object_list(outcome, src=0)
    if outcome[1] is not None:
        raise outcome[1]
    result: T = outcome[0]
    return result


def check_same_on_all_ranks(what: str, value: int, ranks: Ranks) -> None:
    """Raises :class:`DistributedTrainingError` on every rank unless all ranks hold ``value``
    (a rank that did not find the checkpoint would otherwise train from another step)."""
    if not ranks.joined:
        return
    values: list[Any] = [None] * ranks.world_size
    dist.all_gather_object(values, value)
    if len(set(values)) > 1:
        raise DistributedTrainingError(
            f"the ranks disagree on the {what}: {values} (rank order); every rank must read "
            "the same --out directory (a shared filesystem across machines)"
        )


def wait_for_all(ranks: Ranks) -> None:
    """A barrier (the other ranks wait for rank 0's last checkpoint before they return)."""
    if ranks.joined:
        dist.barrier()


__all__ = [
    "Ranks",
    "backend_for",
    "check_same_on_all_ranks",
    "check_shardable",
    "current_ranks",
    "data_parallel_loss",
    "launched_by_torchrun",
    "on_main_rank",
    "process_group",
    "rank_device",
    "shard",
    "wait_for_all",
]
