"""Corrective (DART-style) demonstrations: the arm is pushed off the plan, the labels are not."""

from __future__ import annotations

import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.corpora import episode_spec
from cueflow_rt.sim.record import Demonstration, RecordConfig, Recorder
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.setup import CameraSetup


def _record(noise: float, seed: int = 3) -> tuple[Demonstration, int]:
    profile = load_arm_profile("piper")
    recorder = Recorder(PiperKinematics(profile), profile, RecordConfig(action_noise_rad=noise))
    spec = episode_spec("finetune", seed, CameraSetup.from_profiles())
    demo = recorder.record(spec.scene, instruction=spec.instruction, deploy_instruction="x")
    assert recorder.expert.plan is not None
    reach_steps = len(recorder.expert.plan.segments[0].targets)
    return demo, reach_steps


@pytest.fixture(scope="module")
def clean_and_noisy() -> tuple[Demonstration, Demonstration, int]:
    clean, reach_steps = _record(0.0)
    noisy, _ = _record(0.04)
    return clean, noisy, reach_steps


def test_the_labels_are_the_plan_while_the_states_leave_it(
    clean_and_noisy: tuple[Demonstration, Demonstration, int],
) -> None:
    clean, noisy, reach = clean_and_noisy
    # The reach segment's targets are walked by index, so the labels of both runs agree...
    assert np.array_equal(clean.action[:reach], noisy.action[:reach])
    # ...while the measured arm wandered off them (and never did without noise).
    drift = np.abs(noisy.state[:reach, :6] - clean.state[:reach, :6]).max()
    assert drift > 0.01


def test_a_pushed_expert_still_delivers(
    clean_and_noisy: tuple[Demonstration, Demonstration, int],
) -> None:
    clean, noisy, _ = clean_and_noisy
    assert clean.outcome is Outcome.SUCCESS
    assert noisy.outcome is Outcome.SUCCESS
    # The gripper never gets an offset: it closes on the handle where the plan says.
    assert np.array_equal(np.unique(clean.action[:, 6]), np.unique(noisy.action[:, 6]))


def test_the_offsets_are_seeded() -> None:
    a, _ = _record(0.04, seed=5)
    b, _ = _record(0.04, seed=5)
    assert np.array_equal(a.state, b.state)
