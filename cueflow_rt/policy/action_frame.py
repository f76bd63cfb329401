"""The frame a base's action chunk is expressed in: ``absolute`` joint targets, or ``delta``
joint targets relative to the observation's joint state (openpi's delta actions).

Why a delta frame: the chunk's targets are normalized with the corpus's mean and std, and in the
absolute frame the std is that of the whole workspace (0.66 rad for the base joint, 1.25 rad for
the wrist's roll in the fine-tuning corpus). The last centimetres before a grasp are then a small
fraction of one normalized unit, and the flow loss barely pays for them. Relative to the state
the same corpus spreads 0.27 and 0.31 rad, so an error there weighs 2.4 and 4 times as much.

Only the six joint columns move to the state's frame; the gripper column stays absolute (a
command to open or close does not depend on how open the jaws are now). The conversion is
relative to the state the policy is given, noise included (``policy/state_noise.py``): at
serving the state it is given is the one its chunk is added back to, so both frames learn the
same function of their input. Everything outside the policy (server, bridge, queue, RTC
leftovers) stays in absolute targets: :meth:`CueflowVLA.unnormalize_actions` adds the state back.
"""

from __future__ import annotations

import torch

from cueflow_rt.policy.errors import ActionFrameError

ACTION_FRAMES = ("absolute", "delta")
# The first six action and state entries are joint angles (rad); the seventh is the gripper.
JOINTS = 6


def check_action_frame(frame: str) -> None:
    """ActionFrameError unless ``frame`` is one of :data:`ACTION_FRAMES`."""
    if frame not in ACTION_FRAMES:
        raise ActionFrameError(f"action frame {frame!r}: one of {', '.join(ACTION_FRAMES)}")


def _joint_offset(actions: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
    """The (B, 1, D) offset of the delta frame: the state's joints, 0 on the gripper column."""
    if state is None:
        raise ActionFrameError("a delta-frame chunk needs the joint state it is relative to")
    if state.dim() != 2 or state.shape[0] not in (1, actions.shape[0]):
        raise ActionFrameError(
            f"the state must be (B, state_dim) for a chunk of {tuple(actions.shape)}, "
            f"got {tuple(state.shape)}"
        )
    joints = min(JOINTS, int(actions.shape[-1]), int(state.shape[-1]))
    offset = torch.zeros(
        state.shape[0], 1, actions.shape[-1], dtype=actions.dtype, device=actions.device
    )
    offset[:, 0, :joints] = state[:, :joints].to(device=actions.device, dtype=actions.dtype)
    return offset


def to_policy_frame(actions: torch.Tensor, state: torch.Tensor | None, frame: str) -> torch.Tensor:
    """Absolute targets (B, H, D) -> the policy's frame; ``state`` (B, state_dim) in raw units
    (ignored in the absolute frame)."""
    if frame == "absolute":
        return actions
    check_action_frame(frame)
    return actions - _joint_offset(actions, state)


def to_absolute(actions: torch.Tensor, state: torch.Tensor | None, frame: str) -> torch.Tensor:
    """The inverse of :func:`to_policy_frame`: the policy's frame (B, H, D) -> absolute targets."""
    if frame == "absolute":
        return actions
    check_action_frame(frame)
    return actions + _joint_offset(actions, state)
