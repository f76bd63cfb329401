"""The mobile base profile: where the arm sits on it and the pose it carries objects in."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from cueflow_rt.config._reader import N_JOINTS, FloatTuple, Vec3, open_profile


@dataclass(frozen=True)
class BaseProfile:
    """The mobile base: where the arm sits on it, and the arm pose it carries objects in."""

    name: str
    model: str
    source: Path
    arm_mount_xyz: Vec3  # the arm's base_link in the base frame, m
    arm_mount_rpy: Vec3
    stationary_while_manipulating: bool
    holding_pose: FloatTuple  # arm joints (rad) while the base moves with a grasped object
    holding_keeps_grip: bool  # the gripper keeps its grip (no width target) in the holding pose


def load_base_profile(name_or_path: str | os.PathLike[str]) -> BaseProfile:
    """Load ``hw_profiles/bases/<name>.toml`` (or a path) into a :class:`BaseProfile`."""
    root, path = open_profile("base", name_or_path)
    mount = root.table("arm_mount")
    xyz, rpy = mount.vec3("xyz"), mount.vec3("rpy")
    mount.done()
    holding = root.table("holding_pose")
    joints = holding.numbers("joints", N_JOINTS)
    keeps_grip = holding.flag("keeps_grip")
    holding.done()
    out = BaseProfile(
        name=root.string("name"),
        model=root.string("model"),
        source=path,
        arm_mount_xyz=xyz,
        arm_mount_rpy=rpy,
        stationary_while_manipulating=root.flag("stationary_while_manipulating"),
        holding_pose=joints,
        holding_keeps_grip=keeps_grip,
    )
    root.done()
    return out
