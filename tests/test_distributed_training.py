"""Training under torchrun: two CPU processes (gloo on 127.0.0.1) train as one process with the
same global batch would, resume exactly, and the ``cueflow train`` entry functions run so.

One torchrun launch (``ddp_worker.py``) trains every two-process run the tests look at; the
one-process runs are trained here, in the test's own process (no torchrun: the plain path).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import ddp_worker
import numpy as np
import pytest
import torch

from cueflow_rt.policy.checkpoint import load_base, manifest_step
from cueflow_rt.policy.distributed import (
    Ranks,
    backend_for,
    check_shardable,
    launched_by_torchrun,
    process_group,
    rank_device,
    shard,
)
from cueflow_rt.policy.errors import DistributedTrainingError
from cueflow_rt.policy.loop import StepBatchSampler, batch_indices, step_generator
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.train import train_base
from cueflow_rt.steer import load_adapter

REPO = Path(__file__).resolve().parents[1]

# Two ranks average their two shard-mean gradients where one process takes the mean over the
# whole batch: the same gradient up to float32 rounding (~1e-7 relative). AdamW divides each
# gradient by its own magnitude, so where the exact gradient is zero (the attention key biases:
# softmax cancels them) the rounding becomes a full step of +-lr either way. The weights are
# hence compared as a whole: the norm of their difference, relative to the norm of what the
# training changed, is under this (measured ~1e-3; a run without the gradient averaging, each
# rank stepping on its own shard, is far off it).
RELATIVE_TOLERANCE = 1e-2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def two_process_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The runs of ``ddp_worker.py`` on two gloo ranks; (their directory, torchrun's stdout
    and stderr)."""
    out = tmp_path_factory.mktemp("ddp")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
    }
    if sys.platform.startswith("linux"):
        env["GLOO_SOCKET_IFNAME"] = "lo"  # the ranks talk over the loopback interface only
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
        "--master-addr", "127.0.0.1", "--master-port", str(free_port()),
        str(Path(__file__).with_name("ddp_worker.py")), str(out),
    ]  # fmt: skip
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, done.stdout + done.stderr


def kept(out: Path, name: str, rank: int) -> dict[str, torch.Tensor]:
    state: dict[str, torch.Tensor] = torch.load(out / f"{name}.rank{rank}.pt", weights_only=True)
    return state


def max_difference(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def distance(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """The Euclidean norm of ``a - b`` over the floating-point tensors of both."""
    keys = [k for k in a if a[k].is_floating_point()]
    return float(sum(float(((a[k] - b[k]).double() ** 2).sum()) for k in keys) ** 0.5)


def test_two_processes_train_as_one_with_the_same_global_batch(
    two_process_runs: tuple[Path, str], tmp_path: Path
) -> None:
    out, _ = two_process_runs
    one = train_base(
        ddp_worker.dataset(), ddp_worker.CONFIG, ddp_worker.EQUAL_CONFIG, tmp_path / "one"
    ).state_dict()
    rank0, rank1 = kept(out, "equal", 0), kept(out, "equal", 1)
    assert max_difference(rank0, rank1) == 0.0  # one update, applied on every rank
    assert sorted(p.name for p in out.glob("saved-by-rank*")) == ["saved-by-rank0"]
    written = load_base(out / "equal").state_dict()
    assert max_difference(written, rank0) == 0.0  # rank 0's weights are the checkpoint
    torch.manual_seed(ddp_worker.LOOP.seed)
    fresh = CueflowVLA(ddp_worker.CONFIG).named_parameters()
    start = {**one, **{k: p.detach() for k, p in fresh}}  # the buffers as trained
    trained = distance(one, start)
    assert trained > 1.0  # the comparison is of real training, not of untouched weights
    assert distance(rank0, one) < RELATIVE_TOLERANCE * trained


def test_two_processes_resume_exactly(two_process_runs: tuple[Path, str]) -> None:
    out, _ = two_process_runs
    for rank in (0, 1):
        assert max_difference(kept(out, "resumed", rank), kept(out, "straight", rank)) == 0.0
    assert max_difference(kept(out, "resumed", 0), kept(out, "resumed", 1)) == 0.0
    assert manifest_step(out / "resumed") == ddp_worker.LOOP.steps


def test_the_adapter_trainer_keeps_the_ranks_in_step(two_process_runs: tuple[Path, str]) -> None:
    out, _ = two_process_runs
    rank0, rank1 = kept(out, "adapter", 0), kept(out, "adapter", 1)
    assert max_difference(rank0, rank1) == 0.0
    assert max_difference(load_adapter(out / "adapter").state_dict(), rank0) == 0.0


def test_cli_trainers_run_under_torchrun(two_process_runs: tuple[Path, str]) -> None:
    out, output = two_process_runs
    assert manifest_step(out / "cli_base") == 2 and manifest_step(out / "cli_adapter") == 2
    load_base(out / "cli_base")
    load_adapter(out / "cli_adapter")
    ref = json.loads((out / "cli_adapter" / "base_ref.json").read_text())
    assert ref["base"] == str(out / "cli_base")
    # Rank 0 alone reports, a refused batch size too (as one line, exit status 2).
    assert output.count("base checkpoint:") == 1 and output.count("adapter checkpoint:") == 1
    assert output.count("cueflow train base: a global batch of 3 samples") == 1
    assert not (out / "refused").exists()


def test_the_ranks_shards_make_up_the_one_process_batch() -> None:
    loop = ddp_worker.LOOP
    one = list(StepBatchSampler(8, loop, start=1))
    two = [list(StepBatchSampler(8, loop, 1, Ranks(r, 2, r, joined=True))) for r in (0, 1)]
    assert [a + b for a, b in zip(*two, strict=True)] == one
    indices = batch_indices(8, 4, 0, 0)
    assert shard(indices, Ranks()).tolist() == indices.tolist()


def test_each_rank_draws_its_own_noise_and_rank_0_the_one_process_noise() -> None:
    def draw(rank: int) -> torch.Tensor:
        return torch.rand(4, generator=step_generator(3, 5, rank=rank))

    assert torch.equal(draw(0), torch.rand(4, generator=step_generator(3, 5)))
    assert torch.equal(draw(1), draw(1))  # derived from (seed, step, rank), not from the clock
    assert not torch.equal(draw(0), draw(1))


def test_a_global_batch_that_does_not_split_evenly_is_refused() -> None:
    two = Ranks(0, 2, 0, joined=True)
    check_shardable(4, 100, two)
    check_shardable(64, 6, two)  # the whole dataset (6) is the batch: 3 each
    for batch_size, dataset_size in ((5, 100), (64, 7), (64, 1)):
        with pytest.raises(DistributedTrainingError, match="multiple of the process count"):
            check_shardable(batch_size, dataset_size, two)
    check_shardable(5, 3, Ranks())  # one process takes any batch


def test_torchrun_is_detected_from_its_environment_only() -> None:
    assert launched_by_torchrun({"WORLD_SIZE": "2", "LOCAL_RANK": "1", "RANK": "1"})
    assert not launched_by_torchrun({"WORLD_SIZE": "2"})
    assert not launched_by_torchrun({})
    if not launched_by_torchrun():
        with process_group("cpu") as device:  # the plain path: no process group
            assert device == "cpu" and not torch.distributed.is_initialized()


def test_each_rank_trains_on_its_own_gpu_over_nccl() -> None:
    assert rank_device("cuda", 3) == "cuda:3" and rank_device("cuda:0", 1) == "cuda:1"
    assert rank_device("cpu", 1) == "cpu"
    assert backend_for("cuda:1") == "nccl" and backend_for("cpu") == "gloo"
    assert np.array_equal(shard(np.arange(6), Ranks(2, 3, 0, True)), [4, 5])
