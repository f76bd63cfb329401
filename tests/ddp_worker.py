"""One rank of the two-process training runs of ``test_distributed_training.py``, started by
torchrun: ``python -m torch.distributed.run --nproc-per-node 2 ... tests/ddp_worker.py OUT``.

Every rank trains the same runs into the same directories under ``OUT`` (rank 0 writes the
checkpoints) and saves its own weights as ``NAME.rankR.pt``, so the test can check that the
ranks hold the same weights and compare rank 0's to a one-process run of the same settings.
The run settings live here so the test's one-process runs use exactly these.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from cueflow_rt.policy.checkpoint import save_base
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.distributed import current_ranks, process_group
from cueflow_rt.policy.loop import LoopConfig
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseTrainConfig, ObjectiveParts, train_base, train_base_main
from cueflow_rt.steer import AdapterConfig
from cueflow_rt.steer.train import AdapterTrainConfig, train_adapter, train_adapter_main

CONFIG = tiny_base_config()
GLOBAL_BATCH = 4
LOOP = LoopConfig(steps=4, batch_size=GLOBAL_BATCH, lr=1e-2, warmup_steps=1, save_every=100)
RESUME_STOP = 2  # the resumed run is "interrupted" after this many steps
CLI_RUN = ["--dataset", "synthetic:4", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1"]


def dataset() -> SyntheticFlowDataset:
    return SyntheticFlowDataset(CONFIG, episodes=4, frames_per_episode=2)  # 8 samples


class NoiselessFlowObjective:
    """The flow loss at a fixed flow time with zero noise: a loss with no draws at all, so a
    two-process run and a one-process run of the same global batch compute the same gradient
    (the real flow loss draws each rank's noise from that rank's own generator)."""

    def parts(
        self,
        model: CueflowVLA,
        tokenizer: WordTokenizer,
        config: BaseTrainConfig,
        out: Path,
        resuming: bool,
    ) -> ObjectiveParts:
        def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
            prefix = model.prefix(batch.observation(tokenizer))
            actions = model.normalize_actions(batch.actions)
            tau = torch.full((batch.size,), 0.5)
            velocity, _ = model.step(prefix, 0.5 * actions, tau)
            loss = F.mse_loss(velocity, -actions)  # the velocity target at zero noise
            return loss, {"flow": float(loss.detach())}

        def save(directory: Path) -> None:
            save_base(directory, model)
            # Which ranks wrote a checkpoint: the test expects rank 0 alone.
            (directory.parent / f"saved-by-rank{current_ranks().rank}").touch()

        return ObjectiveParts(loss_fn, [], save)


EQUAL_CONFIG = BaseTrainConfig(loop=LOOP, objective=NoiselessFlowObjective())
RESUME_CONFIG = BaseTrainConfig(loop=LOOP, generic_prompt_prob=0.5)  # the real flow loss


def adapter_run(data: SyntheticFlowDataset, out: Path) -> torch.nn.Module:
    """The adapter trainer with its contrastive terms (negatives from each rank's own shard)."""
    torch.manual_seed(0)
    base = CueflowVLA(CONFIG)
    tokenizer = WordTokenizer(CONFIG.vocab, CONFIG.max_tokens)
    config = AdapterTrainConfig(loop=LOOP, swap_prob=0.5)
    adapter_config = AdapterConfig.for_policy(base.spec, CONFIG.cue_grid)
    return train_adapter(
        data,
        base,
        tokenizer,
        adapter_config,
        config,
        out,
        num_visual_tokens=CONFIG.num_visual_tokens,
    )


def keep(model: torch.nn.Module, out: Path, name: str) -> None:
    torch.save(model.state_dict(), out / f"{name}.rank{current_ranks().rank}.pt")


def main(out: Path) -> int:
    torch.set_num_threads(1)
    with process_group("cpu"):
        data = dataset()
        keep(train_base(data, CONFIG, EQUAL_CONFIG, out / "equal"), out, "equal")
        keep(train_base(data, CONFIG, RESUME_CONFIG, out / "straight"), out, "straight")
        train_base(data, CONFIG, RESUME_CONFIG, out / "resumed", stop_after=RESUME_STOP)
        keep(train_base(data, CONFIG, RESUME_CONFIG, out / "resumed"), out, "resumed")
        keep(adapter_run(data, out / "adapter"), out, "adapter")
        base = str(out / "cli_base")
        assert train_base_main([*CLI_RUN, "--tiny", "--out", base]) == 0
        adapter = ["--out", str(out / "cli_adapter"), "--base", base]
        assert train_adapter_main([*CLI_RUN, *adapter]) == 0
        odd_batch = [*CLI_RUN, "--batch-size", "3", "--tiny", "--out", str(out / "refused")]
        assert train_base_main(odd_batch) == 2  # 3 samples do not split across 2 ranks
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
