"""Hardware profiles: TOML files under ``hw_profiles/`` loaded into frozen, typed dataclasses.

A profile is data, not code: a user describes a new arm, camera or base by writing a TOML file
(``hw_profiles/<name>/arm.toml``, ``hw_profiles/cameras/<name>.toml``,
``hw_profiles/bases/<name>.toml``) and loads it by name or path. Every field is checked on load;
a missing, misspelt or mistyped field raises :class:`ProfileError`, which names the file, the
table and the field (``hw_profiles/piper/arm.toml: [limits] joint_min: expected 6 numbers, got 5``).

A profile may start from another with ``extends = "<name or relative path>"``: tables merge key by
key, any other value (arrays included) is replaced. Relative file paths inside a profile resolve
against the file that wrote them.

Extra search roots come from ``CUEFLOW_HW_PROFILES`` (``os.pathsep``-separated), searched before
the repository's own ``hw_profiles/``.
"""

from cueflow_rt.config._reader import ProfileError, available_profiles, profile_roots
from cueflow_rt.config.arm import (
    ArmProfile,
    CanSettings,
    CheckedPoint,
    FaultReaction,
    FaultReactions,
    FirmwareLimits,
    FirmwareSpec,
    GripperSpec,
    JointLimits,
    KeepOutBox,
    KinematicsSpec,
    Rates,
    SafetySettings,
    load_arm_profile,
)
from cueflow_rt.config.base import BaseProfile, load_base_profile
from cueflow_rt.config.camera import CameraMount, CameraProfile, StereoCrop, load_camera_profile

__all__ = [
    "ArmProfile",
    "BaseProfile",
    "CameraMount",
    "CameraProfile",
    "CanSettings",
    "CheckedPoint",
    "FaultReaction",
    "FaultReactions",
    "FirmwareLimits",
    "FirmwareSpec",
    "GripperSpec",
    "JointLimits",
    "KeepOutBox",
    "KinematicsSpec",
    "ProfileError",
    "Rates",
    "SafetySettings",
    "StereoCrop",
    "available_profiles",
    "load_arm_profile",
    "load_base_profile",
    "load_camera_profile",
    "profile_roots",
]
