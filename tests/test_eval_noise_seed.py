"""The learned policies' noise seed per evaluation episode: each scene's own seed by default (so
no table rests on one noise sequence), or one fixed seed for every episode."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch

from cueflow_rt.eval import runner
from cueflow_rt.eval.episode import EpisodeSpec
from cueflow_rt.eval.methods import MethodKind, MethodSpec
from cueflow_rt.noise_scale import noise_seed_arg
from cueflow_rt.policy import CueflowVLA, tiny_base_config
from cueflow_rt.policy.checkpoint import save_base

torch.set_num_threads(1)


def test_the_flag_takes_an_integer_or_episode() -> None:
    assert noise_seed_arg("episode") is None
    assert noise_seed_arg("0") == 0 and noise_seed_arg("17") == 17
    for bad in ("-1", "one", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            noise_seed_arg(bad)
    assert runner.RunSettings().noise_seed is None  # the default: each scene's own seed


def test_each_episode_draws_its_own_noise_unless_one_seed_is_fixed(tmp_path: Path) -> None:
    torch.manual_seed(0)
    save_base(tmp_path / "base", CueflowVLA(tiny_base_config()))
    spec = MethodSpec("Base", MethodKind.POLICY.value, str(tmp_path / "base"))
    episodes = [EpisodeSpec("I", "training", seed, "pick up the black bag", "bag_black", i)
                for i, seed in enumerate((20011, 20012))]  # fmt: skip

    def first_noises(settings: runner.RunSettings) -> list[torch.Tensor]:
        out = []
        for episode in episodes:
            runner.run_one(spec, episode, settings)
            predictor = runner._context().methods[spec].predictor  # type: ignore[attr-defined]
            predictor.reset()  # the noise the episode started from
            out.append(predictor.next_noise())
        return out

    own = first_noises(runner.RunSettings(max_steps=2))
    assert not torch.equal(own[0], own[1])
    fixed = first_noises(runner.RunSettings(max_steps=2, noise_seed=5))
    assert torch.equal(fixed[0], fixed[1])


def test_the_latency_rollout_seeds_each_scene_its_own_noise() -> None:
    import numpy as np

    from cueflow_rt.eval.latency import PredictorMethod
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene
    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.manual_seed(0)
    frame = np.zeros((8, 8, 3), np.uint8)
    scene = build_scene(Setting.I, 20011, Viewpoint.TRAINING, CameraSetup.from_profiles())
    own = PredictorMethod(ChunkPredictor(CueflowVLA(tiny_base_config())))
    assert own.begin(scene, frame, "pick up the black bag") is None
    assert own.predictor.seed == 20011
    fixed = PredictorMethod(ChunkPredictor(CueflowVLA(tiny_base_config())), noise_seed=0)
    fixed.begin(scene, frame, "pick up the black bag")
    assert fixed.predictor.seed == 0
