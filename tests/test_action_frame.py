"""The delta action frame (``policy/action_frame.py``): chunks relative to the observation's
joints, the gripper absolute; statistics, training and serving in that frame, and absolute
targets out of the predictor either way."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_runs import TINY_RUN

from cueflow_rt.policy import CueflowVLA, save_base, tiny_base_config
from cueflow_rt.policy.action_frame import JOINTS, check_action_frame, to_absolute, to_policy_frame
from cueflow_rt.policy.checkpoint import load_base
from cueflow_rt.policy.config import BaseConfig, config_from_dict, config_to_dict
from cueflow_rt.policy.data import compute_normalization
from cueflow_rt.policy.errors import ActionFrameError
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.policy.train import train_base_main
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc_predict import predict_rtc

torch.set_num_threads(1)


def test_the_delta_frame_moves_the_joints_by_the_state_and_leaves_the_gripper() -> None:
    actions, state = torch.randn(3, 5, 7), torch.randn(3, 7)
    delta = to_policy_frame(actions, state, "delta")
    torch.testing.assert_close(delta[..., :JOINTS], actions[..., :JOINTS] - state[:, None, :JOINTS])
    assert torch.equal(delta[..., JOINTS:], actions[..., JOINTS:])
    torch.testing.assert_close(to_absolute(delta, state, "delta"), actions)
    assert to_policy_frame(actions, None, "absolute") is actions  # no state needed, no copy


def test_one_state_serves_every_draw_of_a_chunk() -> None:
    actions, state = torch.randn(4, 5, 7), torch.randn(1, 7)
    delta = to_policy_frame(actions, state, "delta")
    torch.testing.assert_close(delta[2, :, :JOINTS], actions[2, :, :JOINTS] - state[:, :JOINTS])


def test_a_delta_chunk_without_its_state_or_with_a_wrong_one_is_refused() -> None:
    actions = torch.randn(2, 5, 7)
    with pytest.raises(ActionFrameError, match="needs the joint state"):
        to_absolute(actions, None, "delta")
    with pytest.raises(ActionFrameError, match="must be"):
        to_policy_frame(actions, torch.randn(3, 7), "delta")
    with pytest.raises(ActionFrameError, match="one of"):
        check_action_frame("relative")
    with pytest.raises(ActionFrameError):
        BaseConfig(action_frame="tcp")


def test_a_config_written_before_the_field_reads_as_absolute() -> None:
    data = config_to_dict(BaseConfig())
    del data["action_frame"]
    assert config_from_dict(BaseConfig, data).action_frame == "absolute"


def test_the_statistics_are_those_of_the_chosen_frame() -> None:
    cfg = tiny_base_config()
    dataset = SyntheticFlowDataset(cfg, episodes=3)
    absolute = compute_normalization(dataset)
    delta = compute_normalization(dataset, action_frame="delta")
    chunks = torch.stack([torch.as_tensor(dataset[i]["actions"]) for i in range(len(dataset))])
    states = torch.stack([torch.as_tensor(dataset[i]["state"]) for i in range(len(dataset))])
    moved = (chunks - torch.nn.functional.pad(states[:, :JOINTS], (0, 1))[:, None]).flatten(0, 1)
    torch.testing.assert_close(delta.action_mean, moved.mean(0))
    torch.testing.assert_close(delta.action_std, moved.std(0, unbiased=False))
    torch.testing.assert_close(delta.state_mean, absolute.state_mean)
    assert not torch.allclose(delta.action_mean, absolute.action_mean)


def _delta_base(tmp_path: Path) -> tuple[Path, dict[str, object]]:
    torch.manual_seed(0)
    cfg = tiny_base_config(action_frame="delta")
    base = CueflowVLA(cfg)
    base.set_normalization(
        torch.full((7,), 0.1), torch.full((7,), 0.5), torch.zeros(7), torch.ones(7)
    )
    save_base(tmp_path / "base", base)
    return tmp_path / "base", SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]


def test_the_predictor_serves_absolute_targets_from_a_delta_base(tmp_path: Path) -> None:
    base, sample = _delta_base(tmp_path)
    predictor = ChunkPredictor.from_checkpoints(base, seed=2)
    args = (sample["images"], sample["state"], sample["instruction"])
    chunk = predictor.predict(*args)
    predictor.reset()
    obs, _ = predictor.model_inputs(*args, None)
    normalized = predictor.sampler.sample(obs, None, predictor.next_noise(), predictor.num_steps)
    in_frame = (normalized[0] * 0.5 + 0.1).numpy()  # the sampled chunk, relative to the state
    state = np.asarray(sample["state"], np.float32)
    np.testing.assert_allclose(chunk[:, :JOINTS], in_frame[:, :JOINTS] + state[:JOINTS], atol=1e-5)
    np.testing.assert_allclose(chunk[:, JOINTS:], in_frame[:, JOINTS:], atol=1e-5)
    other = np.asarray(sample["state"], np.float32) + 0.3  # the same chunk moves with the state
    predictor.reset()
    moved = predictor.predict(sample["images"], other, sample["instruction"])
    assert not np.allclose(moved, chunk)


def test_a_guided_leftover_is_taken_relative_to_the_state(tmp_path: Path) -> None:
    base, sample = _delta_base(tmp_path)
    state = np.asarray(sample["state"], np.float32)
    leftover = np.tile(state[None], (4, 1))
    leftover[:, :JOINTS] += 0.5  # far from what the untrained base samples
    args = (sample["images"], sample["state"], sample["instruction"])
    plain = ChunkPredictor.from_checkpoints(base, seed=2).predict(*args)
    guided = predict_rtc(
        ChunkPredictor.from_checkpoints(base, seed=2), *args, None, leftover, 2, 2,
        method="guided", max_guidance=50.0,
    )  # fmt: skip
    # Guidance pulls the frozen rows onto the leftover, which is in absolute units.
    near = np.abs(guided[:2, :JOINTS] - leftover[:2, :JOINTS]).mean()
    assert near < 0.5 * np.abs(plain[:2, :JOINTS] - leftover[:2, :JOINTS]).mean()


def test_the_trainer_fine_tunes_into_the_delta_frame_and_resumes_in_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    init = tmp_path / "init"
    assert train_base_main([*TINY_RUN, "--tiny", "--seed", "0", "--out", str(init)]) == 0
    absolute = load_base(init)
    out = tmp_path / "delta"
    argv = [*TINY_RUN, "--init", str(init), "--out", str(out), "--action-frame", "delta"]
    assert train_base_main(argv) == 0
    delta = load_base(out)
    assert delta.config.action_frame == "delta"
    assert not torch.allclose(delta.action_mean, absolute.action_mean)  # statistics made anew
    saved = json.loads((out / "config.json").read_text())["config"]
    assert saved["action_frame"] == "delta"
    more = [*argv[:3], "4", *argv[4:]]  # two more steps: the resumed run stays in its frame
    assert train_base_main(more) == 0
    assert load_base(out).config.action_frame == "delta"
    torch.testing.assert_close(load_base(out).action_mean, delta.action_mean)
    bad = [*argv[:-4], "--out", str(tmp_path / "bad"), "--action-frame", "delta"]
    assert train_base_main([*bad, "--state-dropout", "0.3"]) == 2
    assert "--state-dropout" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_a_fresh_delta_base_trains_from_the_flag(tmp_path: Path) -> None:
    out = tmp_path / "fresh"
    assert train_base_main([*TINY_RUN, "--tiny", "--out", str(out), "--action-frame", "delta"]) == 0
    assert load_base(out).config.action_frame == "delta"
