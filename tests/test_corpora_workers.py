"""Corpus generation gives the same demonstrations with worker processes as without."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.corpora import GenerationReport, generate
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.setup import CameraSetup


@pytest.mark.slow
def test_workers_change_nothing_but_the_time() -> None:
    profile = load_arm_profile("piper")
    recorder = Recorder(PiperKinematics(profile), profile)
    cameras = CameraSetup.from_profiles()
    runs = []
    for workers in (1, 2):
        report = GenerationReport("counterfactual")
        demos = list(
            generate(
                "counterfactual",
                2,
                recorder,
                cameras,
                first_seed=40,
                report=report,
                progress=False,
                workers=workers,
            )
        )
        runs.append(demos)
        assert report.episodes == 2
    for a, b in zip(*runs, strict=True):
        assert a.meta["seed"] == b.meta["seed"]
        assert np.array_equal(a.images, b.images)
        assert np.array_equal(a.action, b.action)
        assert np.array_equal(a.cue, b.cue)
