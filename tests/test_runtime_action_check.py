"""The bridge refuses a server whose actions mean something else than its arm's profile."""

from __future__ import annotations

import dataclasses

import pytest

from cueflow_rt.config import load_arm_profile
from cueflow_rt.runtime.action_check import (
    ActionSpecMismatchError,
    check_action_spec,
    expected_action_spec,
)

REAL = load_arm_profile("piper")
EMULATED = load_arm_profile("piper_emulated")


def server_spec(**changes: object) -> object:
    spec = dataclasses.replace(expected_action_spec(REAL, horizon=16), trained_in="real")
    return dataclasses.replace(spec, **changes)


def test_matching_spec_passes() -> None:
    check_action_spec(server_spec(), REAL)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (
            {
                "joint_names": (
                    "joint2",
                    "joint1",
                    "joint3",
                    "joint4",
                    "joint5",
                    "joint6",
                    "gripper",
                )
            },
            "joint_names",
        ),
        ({"units": ("deg",) * 6 + ("m",)}, "units"),
        ({"zero_convention": "old"}, "zero_convention"),
        ({"action_rate_hz": 30.0}, "action_rate_hz"),
        ({"normalization": "mean_std"}, "normalization"),
        ({"gripper_unit": "m_finger"}, "gripper_unit"),
    ],
)
def test_each_mismatch_is_refused(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ActionSpecMismatchError, match=message):
        check_action_spec(server_spec(**changes), REAL)  # type: ignore[arg-type]


def test_sim_checkpoint_needs_an_override_on_a_real_arm_only() -> None:
    sim = server_spec(trained_in="sim")
    with pytest.raises(ActionSpecMismatchError, match="simulation"):
        check_action_spec(sim, REAL)  # type: ignore[arg-type]
    check_action_spec(sim, REAL, allow_sim_checkpoint=True)  # type: ignore[arg-type]
    check_action_spec(sim, EMULATED)  # type: ignore[arg-type]
