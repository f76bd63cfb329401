"""The bridge's check of a server before anything moves: do its actions mean what this arm's
profile means? Joint order, units, zero convention and action rate must match exactly, and a
checkpoint trained in simulation is refused on a real arm unless the operator overrides it.

Robot side: no torch, only the profile and the server's declared :class:`ActionSpec`.
"""

from __future__ import annotations

from cueflow_rt._rust import CueflowError
from cueflow_rt.config import ArmProfile
from cueflow_rt.runtime.spec import PIPER_JOINT_NAMES, ActionSpec

# Interfaces that reach no real arm: python-can's in-process bus and our cross-process stand-ins.
EMULATED_INTERFACES = frozenset({"virtual", "udp_multicast"})


class ActionSpecMismatchError(CueflowError, ValueError):
    """The server's actions do not mean what this arm's profile means; nothing was moved."""


def expected_action_spec(profile: ArmProfile, horizon: int) -> ActionSpec:
    """What this arm executes: joint positions in rad plus the gripper opening in m."""
    return ActionSpec(
        joint_names=PIPER_JOINT_NAMES,
        units=("rad",) * 6 + ("m",),
        action_rate_hz=profile.rates.action_hz,
        horizon=horizon,
        zero_convention=profile.firmware.zero_convention,
    )


def check_action_spec(
    server: ActionSpec, profile: ArmProfile, *, allow_sim_checkpoint: bool = False
) -> None:
    """Raise :class:`ActionSpecMismatchError` listing every problem; return quietly when safe."""
    problems = server.mismatches(expected_action_spec(profile, server.horizon))
    real_arm = profile.can.interface not in EMULATED_INTERFACES
    if real_arm and server.trained_in == "sim" and not allow_sim_checkpoint:
        problems.append(
            "the checkpoint was trained in simulation and this profile drives a real arm "
            f"({profile.can.interface}/{profile.can.channel}): pass the explicit override to run it"
        )
    if problems:
        raise ActionSpecMismatchError(
            f"refusing server for profile {profile.name!r}: " + "; ".join(problems)
        )
