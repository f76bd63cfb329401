"""The closed-loop regression check: held-out scenes only, target selection in every record and
table, candidate bases as rows on the same episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cueflow_rt import cli
from cueflow_rt.eval.episode import EpisodeRecord, EpisodeSpec
from cueflow_rt.eval.protocol import TrainingSeedError, build_plan, random_protocol
from cueflow_rt.eval.report import reach_table
from cueflow_rt.policy.checkpoint import save_base
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.sim.corpora import SEED_BASE, is_training_seed
from cueflow_rt.sim.scene import Setting, Viewpoint

torch.set_num_threads(1)


def test_a_plan_on_training_scenes_is_refused() -> None:
    with pytest.raises(TrainingSeedError):
        build_plan(
            [Setting.I],
            [Viewpoint.TRAINING],
            protocol="paper",
            episodes=0,
            first_seed=SEED_BASE["finetune"],
        )


def test_random_plans_never_draw_a_training_seed() -> None:
    plan = random_protocol(Setting.I, Viewpoint.TRAINING, 30, 10_000)
    assert not any(is_training_seed(s.seed) for s in plan)
    assert is_training_seed(SEED_BASE["pretrain"]) and is_training_seed(SEED_BASE["finetune"] + 79)
    assert not is_training_seed(10_000)


def _record(method: str, named: float | None, other: float | None) -> EpisodeRecord:
    episode = EpisodeSpec("I", "training", seed=1, instruction="", target="bag_a", index=0)
    return EpisodeRecord(
        key=f"{method}|{episode.key}",
        method=method,
        episode=episode,
        success=False,
        outcome=None if named is None else "timeout",
        refusal=None if named is not None else "nothing found",
        steps=0,
        chunks=0,
        closest_approach_m=named,
        closest_other_m=other,
        first_grasp=None,
        delivered=(),
        moved=False,
    )


def test_reach_table_gives_both_medians() -> None:
    records = [
        _record("Base", 0.10, 0.12),
        _record("Base", 0.20, 0.10),
        _record("Base", None, None),
    ]
    text = reach_table(records)
    assert "| Base | training/I | 3 | 15.0 | 11.0 |" in text


def test_eval_compares_base_rows_on_the_same_held_out_episodes(tmp_path: Path) -> None:
    torch.manual_seed(0)
    save_base(tmp_path / "a", CueflowVLA(BaseConfig()))
    torch.manual_seed(1)
    save_base(tmp_path / "b", CueflowVLA(BaseConfig()))
    argv = ["eval", "--base", str(tmp_path / "a"), "--base-row", f"new={tmp_path / 'b'}"]
    argv += ["--settings", "I", "--viewpoints", "training", "--episodes", "2"]
    argv += ["--max-steps", "16", "--out", str(tmp_path / "eval"), "--no-progress"]
    assert cli.main(argv) == 0
    report = json.loads((tmp_path / "eval" / "results.json").read_text())
    by_method: dict[str, list[int]] = {}
    for e in report["episodes"]:
        by_method.setdefault(e["method"], []).append(e["episode"]["seed"])
        assert e["closest_other_m"] is not None and e["closest_other_m"] > 0
    assert by_method["Base"] == by_method["Base [new]"]
    table = (tmp_path / "eval" / "table.md").read_text()
    assert "| Base [new] |" in table and "nearest other bag" in table


def test_a_malformed_base_row_is_refused() -> None:
    with pytest.raises(SystemExit):
        cli.main(["eval", "--base-row", "nolabel", "--out", "/nonexistent"])


def test_the_training_command_row_hears_the_command_its_instruction_parses_to(
    tmp_path: Path,
) -> None:
    from cueflow_rt.eval.methods import MethodSpec, PolicyMethod
    from cueflow_rt.steer.predictor import ChunkPredictor

    save_base(tmp_path / "a", CueflowVLA(BaseConfig()))
    predictor = ChunkPredictor.from_checkpoints(tmp_path / "a")
    method = PolicyMethod(predictor, command_prompt=True)
    frame = np.zeros((720, 1280, 3), np.uint8)
    assert method.begin(None, frame, "Grab black bag and place it in the box") is None  # type: ignore[arg-type]
    assert method._prompt == "pick up the black bag and put it into the box"
    assert method.begin(None, frame, "sing me a song") is not None  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unsteered"):
        MethodSpec("x", "policy", "b", "adapter", command_prompt=True)
    argv = ["eval", "--base", str(tmp_path / "a"), "--base-command", "--settings", "I"]
    argv += ["--viewpoints", "training", "--episodes", "1", "--max-steps", "8"]
    assert cli.main([*argv, "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    assert "| Base [training command] |" in (tmp_path / "eval" / "table.md").read_text()
