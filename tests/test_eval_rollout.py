"""The evaluation harness: the expert succeeds through it, a policy runs through it, refusals and
the Wilson interval."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cueflow_rt.eval.methods import ExpertMethod, PolicyMethod
from cueflow_rt.eval.rollout import run_episode
from cueflow_rt.eval.stats import wilson
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)


def scene(seed: int, setting: Setting = Setting.I) -> Scene:
    return build_scene(setting, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())


def test_the_expert_succeeds_through_the_harness(recorder: Recorder) -> None:
    for seed in (0, 1):
        s = scene(seed)
        result = run_episode(
            s, ExpertMethod(recorder.expert), recorder, "give me the black bag", execution_horizon=1
        )
        assert result.success, result
        assert 0 < result.steps < 400 and result.chunks == result.steps
        assert result.closest_approach_m < 0.03  # within the rules' grasp radius
        close = result.first_close  # the expert's one close is the grasp, inside both limits
        assert close is not None and 0 < close.step < result.steps
        assert close.distance_m < 0.03 and close.jaw_deg < 35.0
        assert abs(close.height_m) <= close.distance_m
        assert result.missed_closes == 0  # its one close caught the bag


class _ClapMethod:
    """Holds the arm where it is and closes, opens, closes, ... the gripper, a chunk each."""

    uses_images = False

    def __init__(self) -> None:
        self.chunks = 0

    def begin(self, scene: Scene, first_frame: object, instruction: str,
              cue_instruction: str | None = None) -> None:  # fmt: skip
        return None

    def chunk(self, images: np.ndarray, state: np.ndarray) -> np.ndarray:
        rows = np.tile(state.astype(np.float32), (16, 1))
        rows[:, 6] = 0.0 if self.chunks % 2 == 0 else 0.07
        self.chunks += 1
        return rows


def test_closes_on_nothing_are_counted(recorder: Recorder) -> None:
    result = run_episode(scene(0), _ClapMethod(), recorder, "give me the black bag", max_steps=48)
    # Six chunks of eight steps: three closes, far above every handle, none catching a bag.
    assert result.first_grasp is None and result.first_close is not None
    assert result.missed_closes == 3


def test_an_untrained_policy_runs_to_a_decided_outcome(recorder: Recorder) -> None:
    torch.manual_seed(0)
    base = CueflowVLA(BaseConfig())
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_dim"))
    method = PolicyMethod(ChunkPredictor(base, adapter), OfflineBackend())
    s = scene(2, Setting.II)
    instruction = f"give me the {s.target_bag.spec.descriptor.value} bag"
    result = run_episode(s, method, recorder, instruction, max_steps=24)
    assert result.refusal is None
    assert result.outcome is not None and result.outcome is not Outcome.RUNNING
    assert result.steps == 24 and result.chunks == 3  # 24 steps at 8 per chunk
    assert 0.0 < result.closest_approach_m < 2.0


def test_an_ungroundable_instruction_is_refused_before_moving(recorder: Recorder) -> None:
    torch.manual_seed(0)
    base = CueflowVLA(BaseConfig())
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_dim"))
    method = PolicyMethod(ChunkPredictor(base, adapter), OfflineBackend())
    result = run_episode(scene(3), method, recorder, "give me the bag with order number 9")
    assert result.outcome is None and result.steps == 0 and result.refusal
    assert result.refusal.startswith(("not_found", "hidden"))


def test_wilson_interval() -> None:
    rate = wilson(8, 10)  # textbook value: [0.490, 0.943]
    assert (round(rate.low, 3), round(rate.high, 3)) == (0.49, 0.943)
    zero = wilson(0, 24)
    assert zero.low == 0.0 and 0.13 < zero.high < 0.14
    assert wilson(24, 24).high == 1.0
    with pytest.raises(ValueError):
        wilson(5, 4)


@pytest.mark.slow
def test_eval_command_writes_table_json_and_plot(tmp_path: object) -> None:
    import json
    from pathlib import Path

    from cueflow_rt import cli
    from cueflow_rt.policy.checkpoint import save_base

    out = Path(str(tmp_path))
    torch.manual_seed(0)
    save_base(out / "base", CueflowVLA(BaseConfig()))
    argv = [
        "eval",
        "--base",
        str(out / "base"),
        "--expert",
        "--settings",
        "I",
        "III",
        "--viewpoints",
        "training",
        "--episodes",
        "2",
        "--max-steps",
        "16",
        "--out",
        str(out / "eval"),
        "--no-progress",
    ]
    assert cli.main(argv) == 0
    report = json.loads((out / "eval" / "results.json").read_text())
    success = report["success"]["training"]
    assert set(success) == {"Base", "expert (oracle)"}
    assert success["Base"]["I"]["trials"] == 2
    assert success["Base"]["Average"]["trials"] == 4
    assert len(report["episodes"]) == 8  # 2 methods x 2 settings x 2 episodes
    assert all("closest_approach_m" in e for e in report["episodes"])
    assert (out / "eval" / "success.png").stat().st_size > 0
    assert (out / "eval" / "episodes.jsonl").exists()
    table = (out / "eval" / "table.md").read_text()
    assert "| Base |" in table and "| expert (oracle) |" in table
    assert "Tabletop (training viewpoint): setting III" in table
