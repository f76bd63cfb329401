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

from __future__ import annotations

import enum
import math
import os
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt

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
    "FirmwareVersion",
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

SCHEMA_VERSION = 1
N_JOINTS = 6
_REPO_PROFILES = Path(__file__).resolve().parent.parent / "hw_profiles"

FloatTuple = tuple[float, ...]
_ZeroConvention = Literal["new", "old"]
Vec3 = tuple[float, float, float]


class ProfileError(ValueError):
    """A hardware profile is missing, unreadable or has a wrong field.

    ``path`` is the file, ``field`` the dotted field name (``limits.joint_min``), or ``None`` for
    errors about the whole file.
    """

    def __init__(self, path: Path | str, field: str | None, message: str) -> None:
        self.path = Path(path)
        self.field = field
        self.detail = message
        super().__init__(f"{_display(self.path)}: {_describe_field(field)}{message}")


def _display(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _describe_field(field: str | None) -> str:
    if field is None:
        return ""
    table, _, key = field.rpartition(".")
    return f"[{table}] {key}: " if table else f"{key}: "


# ---------------------------------------------------------------------------------------------
# Reading TOML tables with typed accessors that name the field on error.
# ---------------------------------------------------------------------------------------------


class _Table:
    """One TOML table plus where each of its keys came from (for ``extends``)."""

    def __init__(
        self,
        data: Mapping[str, Any],
        prefix: str,
        origins: Mapping[str, Path],
        default_path: Path,
    ) -> None:
        self._data = data
        self._prefix = prefix
        self._origins = origins
        self._default_path = default_path
        self._used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self._prefix}.{key}" if self._prefix else key

    def path_of(self, key: str) -> Path:
        return self._origins.get(self._name(key), self._default_path)

    def error(self, key: str | None, message: str) -> ProfileError:
        if key is None:
            return ProfileError(self._default_path, self._prefix or None, message)
        return ProfileError(self.path_of(key), self._name(key), message)

    def has(self, key: str) -> bool:
        return key in self._data

    def _get(self, key: str) -> Any:
        self._used.add(key)
        if key not in self._data:
            raise self.error(key, "missing")
        return self._data[key]

    def string(self, key: str) -> str:
        value = self._get(key)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {_kind(value)}")
        return value

    def choice(self, key: str, allowed: tuple[str, ...]) -> str:
        value = self.string(key)
        if value not in allowed:
            raise self.error(key, f"expected one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value

    def flag(self, key: str) -> bool:
        value = self._get(key)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {_kind(value)}")
        return value

    def integer(self, key: str, lo: int | None = None, hi: int | None = None) -> int:
        value = self._get(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {_kind(value)}")
        _check_range(self, key, value, lo, hi)
        return value

    def number(
        self, key: str, lo: float | None = None, hi: float | None = None, positive: bool = False
    ) -> float:
        value = self._get(key)
        number = _as_number(value)
        if number is None:
            raise self.error(key, f"expected a number, got {_kind(value)}")
        if positive and not number > 0:
            raise self.error(key, f"expected a positive number, got {number}")
        _check_range(self, key, number, lo, hi)
        return number

    def numbers(
        self,
        key: str,
        n: int,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> FloatTuple:
        value = self._get(key)
        if not isinstance(value, list):
            raise self.error(key, f"expected {n} numbers, got {_kind(value)}")
        numbers = [_as_number(v) for v in value]
        if any(v is None for v in numbers):
            raise self.error(key, f"expected {n} numbers, got a list holding a non-number")
        if len(numbers) != n:
            raise self.error(key, f"expected {n} numbers, got {len(numbers)}")
        out = tuple(float(v) for v in numbers if v is not None)
        for i, v in enumerate(out):
            if positive and not v > 0:
                raise self.error(key, f"entry {i}: expected a positive number, got {v}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise self.error(key, f"entry {i}: {v} is outside [{lo}, {hi}]")
        return out

    def vec3(self, key: str) -> Vec3:
        x, y, z = self.numbers(key, 3)
        return (x, y, z)

    def integers(
        self, key: str, n: int, lo: int | None = None, hi: int | None = None
    ) -> tuple[int, ...]:
        value = self._get(key)
        if not isinstance(value, list) or any(
            isinstance(v, bool) or not isinstance(v, int) for v in value
        ):
            raise self.error(key, f"expected {n} integers, got {_kind(value)}")
        if len(value) != n:
            raise self.error(key, f"expected {n} integers, got {len(value)}")
        for i, v in enumerate(value):
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise self.error(key, f"entry {i}: {v} is outside [{lo}, {hi}]")
        return tuple(value)

    def strings(self, key: str, n: int | None = None) -> tuple[str, ...]:
        value = self._get(key)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.error(key, f"expected a list of strings, got {_kind(value)}")
        if n is not None and len(value) != n:
            raise self.error(key, f"expected {n} strings, got {len(value)}")
        return tuple(value)

    def file(self, key: str) -> Path:
        """A path relative to the file that wrote it; must exist."""
        raw = self.string(key)
        path = Path(raw)
        if not path.is_absolute():
            path = self.path_of(key).parent / path
        if not path.is_file():
            raise self.error(key, f"file {raw!r} not found (looked at {path})")
        return path

    def table(self, key: str) -> _Table:
        value = self._get(key)
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table [{self._name(key)}], got {_kind(value)}")
        return _Table(value, self._name(key), self._origins, self.path_of(key))

    def tables(self, key: str) -> list[_Table]:
        """An array of tables ``[[key]]``; absent means empty."""
        if key not in self._data:
            self._used.add(key)
            return []
        value = self._get(key)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"expected an array of tables [[{self._name(key)}]]")
        return [
            _Table(v, f"{self._name(key)}[{i}]", self._origins, self.path_of(key))
            for i, v in enumerate(value)
        ]

    def done(self) -> None:
        """Reject keys nobody read: a misspelt optional field must not pass silently."""
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            raise self.error(unknown[0], "unknown field (misspelt?)")


def _as_number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _check_range(table: _Table, key: str, value: float, lo: float | None, hi: float | None) -> None:
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise table.error(key, f"{value} is outside [{lo}, {hi}]")


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


# ---------------------------------------------------------------------------------------------
# Files, names and ``extends``.
# ---------------------------------------------------------------------------------------------


def profile_roots() -> tuple[Path, ...]:
    """Where profile names are looked up, first match wins."""
    extra = [Path(p) for p in os.environ.get("CUEFLOW_HW_PROFILES", "").split(os.pathsep) if p]
    return (*extra, _REPO_PROFILES)


_Kind = Literal["arm", "camera", "base"]


def _candidates(kind: _Kind, name: str) -> Iterator[Path]:
    for root in profile_roots():
        if kind == "arm":
            yield root / name / "arm.toml"
            yield root / f"{name}.toml"
        else:
            yield root / f"{kind}s" / f"{name}.toml"


def _resolve(kind: _Kind, name_or_path: str | os.PathLike[str]) -> Path:
    text = os.fspath(name_or_path)
    path = Path(text)
    looks_like_path = text.endswith(".toml") or os.sep in text or path.is_dir()
    if looks_like_path:
        if path.is_dir():
            path = path / f"{kind}.toml"
        if not path.is_file():
            raise ProfileError(path, None, f"no {kind} profile file here")
        return path
    for candidate in _candidates(kind, text):
        if candidate.is_file():
            return candidate
    known = ", ".join(available_profiles(kind)) or "none"
    raise ProfileError(Path(text), None, f"no {kind} profile named {text!r} (available: {known})")


def available_profiles(kind: _Kind) -> tuple[str, ...]:
    """Names that ``load_<kind>_profile`` accepts, across all roots."""
    names: set[str] = set()
    for root in profile_roots():
        if kind == "arm":
            names.update(p.parent.name for p in root.glob("*/arm.toml"))
        else:
            names.update(p.stem for p in root.glob(f"{kind}s/*.toml"))
    return tuple(sorted(names))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ProfileError(path, None, f"cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(path, None, f"not valid TOML: {exc}") from exc


def _load_merged(
    kind: _Kind, path: Path, seen: tuple[Path, ...] = ()
) -> tuple[dict[str, Any], dict[str, Path]]:
    """The file's data with any ``extends`` chain merged in, and each leaf key's origin file."""
    path = path.resolve()
    if path in seen:
        raise ProfileError(path, "extends", "profiles extend each other in a cycle")
    data = _read_toml(path)
    origins: dict[str, Path] = {}
    _record_origins(data, "", path, origins)
    parent = data.pop("extends", None)
    if parent is None:
        return data, origins
    if not isinstance(parent, str):
        raise ProfileError(path, "extends", f"expected a profile name or path, got {_kind(parent)}")
    relative = path.parent / parent
    parent_path = relative if relative.is_file() else _resolve(kind, parent)
    base, base_origins = _load_merged(kind, parent_path, (*seen, path))
    base_origins.update(origins)
    return _deep_merge(base, data), base_origins


def _record_origins(data: Mapping[str, Any], prefix: str, path: Path, out: dict[str, Path]) -> None:
    for key, value in data.items():
        name = f"{prefix}.{key}" if prefix else key
        out[name] = path
        if isinstance(value, dict):
            _record_origins(value, name, path, out)


def _deep_merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _open(kind: _Kind, name_or_path: str | os.PathLike[str]) -> tuple[_Table, Path]:
    path = _resolve(kind, name_or_path)
    data, origins = _load_merged(kind, path)
    root = _Table(data, "", origins, path.resolve())
    root.integer("schema", SCHEMA_VERSION, SCHEMA_VERSION)
    found = root.string("kind")
    if found != kind:
        raise root.error("kind", f"this is a {found!r} profile, not a {kind!r} profile")
    return root, path.resolve()


# ---------------------------------------------------------------------------------------------
# Arm profile.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class FirmwareVersion:
    """A PiPER firmware version ``S-V<major>.<minor>-<patch>`` (as 0x4AF reports it)."""

    major: int
    minor: int
    patch: int

    @classmethod
    def parse(cls, text: str) -> FirmwareVersion:
        body = text.strip()
        if not body.startswith("S-V"):
            raise ValueError(f"firmware version {text!r}: expected the form S-V1.6-3")
        try:
            major_minor, patch = body[3:].split("-")
            major, minor = major_minor.split(".")
            return cls(int(major), int(minor), int(patch))
        except ValueError:
            raise ValueError(f"firmware version {text!r}: expected the form S-V1.6-3") from None

    def __str__(self) -> str:
        return f"S-V{self.major}.{self.minor}-{self.patch}"


# The two facts the version decides (ref piper_can.md §1.4, §3).
NEW_ZERO_SINCE = FirmwareVersion(1, 6, 3)
MIT_V3_SINCE = FirmwareVersion(1, 8, 8)


@dataclass(frozen=True)
class CanSettings:
    interface: str  # any python-can interface: socketcan, virtual, udp_multicast, ...
    channel: str
    bitrate: int


@dataclass(frozen=True)
class Rates:
    command_hz: float  # the bridge tick and the CAN command-set rate
    action_hz: float  # the policy's action-step rate

    @property
    def command_dt(self) -> float:
        return 1.0 / self.command_hz


@dataclass(frozen=True)
class FirmwareSpec:
    """What the arm's firmware must be; the bridge refuses to activate on anything else."""

    zero_convention: Literal["new", "old"]  # new: fw >= S-V1.6-3 (piper-sdk dh_is_offset=1)
    mit_layout: Literal["v2", "v3"]  # MIT frame packing; v3 from S-V1.8-8
    min_version: FirmwareVersion  # inclusive
    below_version: FirmwareVersion  # exclusive
    mit_enabled: bool

    def accepts(self, version: FirmwareVersion) -> bool:
        return self.min_version <= version < self.below_version

    @property
    def dh_is_offset(self) -> int:
        """piper-sdk's name for the zero convention."""
        return 1 if self.zero_convention == "new" else 0


@dataclass(frozen=True)
class FirmwareLimits:
    """The arm's own second layer: limits written at configure and read back (0x474/5, 0x47A)."""

    write_at_configure: bool
    max_speed: FloatTuple  # rad/s per joint, 0x474 (0..3)
    max_acceleration: FloatTuple  # rad/s^2 per joint, 0x475 (0..5)
    crash_protection_level: tuple[int, ...]  # 0x47A, 0 = off .. 8


@dataclass(frozen=True)
class JointLimits:
    lower: FloatTuple  # rad, the vendor table
    upper: FloatTuple
    margin: FloatTuple  # rad kept clear inside [lower, upper] for every command
    velocity: FloatTuple  # rad/s, smoothing
    acceleration: FloatTuple  # rad/s^2
    jerk: FloatTuple  # rad/s^3

    @property
    def safe_lower(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.lower, dtype=np.float64) + np.asarray(self.margin, dtype=np.float64)

    @property
    def safe_upper(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.upper, dtype=np.float64) - np.asarray(self.margin, dtype=np.float64)


@dataclass(frozen=True)
class GripperSpec:
    """Gripper opening in metres between the jaws (0 = closed); 0x159/0x2A8 units are 0.001 mm."""

    width_min: float
    width_max: float
    max_stroke_setting_mm: int  # 0x47D B1: gripper feedback reads 0 until this is written
    effort: float  # N·m, default grip
    effort_max: float  # N·m, cap on any commanded effort
    velocity: float  # m/s, smoothing
    acceleration: float
    jerk: float
    grasp_width_below: float  # closing and reading below this: something is being grasped
    empty_close_width: float  # closing and reading below this: nothing is in the jaws


@dataclass(frozen=True)
class KinematicsSpec:
    urdf_new_zero: Path
    urdf_old_zero: Path
    base_frame: str
    flange_frame: str
    joint_names: tuple[str, ...]
    tcp_xyz: Vec3  # gripper centre in the flange frame, m
    tcp_rpy: Vec3

    def urdf_for(self, zero_convention: Literal["new", "old"]) -> Path:
        return self.urdf_new_zero if zero_convention == "new" else self.urdf_old_zero


@dataclass(frozen=True)
class KeepOutBox:
    """Axis-aligned box in the arm's base frame that no checked point of the arm may enter."""

    name: str
    lower: Vec3
    upper: Vec3

    def contains(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        inside = np.all((p >= np.asarray(self.lower)) & (p <= np.asarray(self.upper)), axis=1)
        return np.asarray(inside, dtype=np.bool_)


@dataclass(frozen=True)
class CheckedPoint:
    """A point fixed to a link (e.g. the wrist camera's body) that keep-out checks include."""

    name: str
    frame: str
    xyz: Vec3


class FaultReaction(enum.Enum):
    HOLD = "hold"  # decelerate within the smoothing limits and hold the pose, powered
    ESTOP = "estop"  # damped e-stop, 0x150 B0 = 0x01
    HOLD_THEN_ESTOP = "hold_then_estop"  # hold, and e-stop if not recovered within a grace time


_REACTIONS = tuple(r.value for r in FaultReaction)


@dataclass(frozen=True)
class FaultReactions:
    no_fresh_chunk: FaultReaction
    target_rejected: FaultReaction
    send_error: FaultReaction
    repeated_send_failures: FaultReaction
    feedback_stale: FaultReaction
    bus_off: FaultReaction
    arm_collision: FaultReaction
    arm_error: FaultReaction
    user_exception: FaultReaction
    signal: FaultReaction


@dataclass(frozen=True)
class SafetySettings:
    step_clamp_joint: FloatTuple  # rad, max |command - latest feedback| per joint per tick
    step_clamp_gripper: float  # m
    command_timeout_s: float  # no fresh chunk for this long: decelerate and hold
    feedback_stale_timeout_s: float  # no joint feedback for this long: e-stop
    hold_then_estop_s: float  # grace time of HOLD_THEN_ESTOP
    max_consecutive_send_failures: int
    speed_percent: int  # 0x151 B2, the firmware's own speed cap
    rest_pose: FloatTuple  # rad; disable and reset are allowed only near it
    rest_gripper_width: float
    rest_tolerance: float  # rad, max |q - rest| per joint to count as at rest
    keep_out: tuple[KeepOutBox, ...]
    checked_points: tuple[CheckedPoint, ...]
    segment_samples: int  # points checked along each link segment, ends excluded
    fault_reactions: FaultReactions


@dataclass(frozen=True)
class ArmProfile:
    name: str
    model: str
    source: Path
    can: CanSettings
    rates: Rates
    firmware: FirmwareSpec
    firmware_limits: FirmwareLimits
    kinematics: KinematicsSpec
    limits: JointLimits
    gripper: GripperSpec
    safety: SafetySettings

    @property
    def urdf_path(self) -> Path:
        """The URDF for the zero convention this profile's firmware uses."""
        return self.kinematics.urdf_for(self.firmware.zero_convention)


def load_arm_profile(name_or_path: str | os.PathLike[str]) -> ArmProfile:
    """Load ``hw_profiles/<name>/arm.toml`` (or a path) into an :class:`ArmProfile`."""
    root, path = _open("arm", name_or_path)
    name = root.string("name")
    model = root.string("model")
    can = _parse_can(root.table("can"))
    rates = _parse_rates(root.table("rates"))
    firmware = _parse_firmware(root.table("firmware"))
    kinematics = _parse_kinematics(root.table("kinematics"))
    limits = _parse_limits(root.table("limits"))
    firmware_limits = _parse_firmware_limits(root.table("firmware_limits"), limits)
    gripper = _parse_gripper(root.table("gripper"))
    safety = _parse_safety(root.table("safety"), limits, gripper, rates)
    root.done()
    return ArmProfile(
        name,
        model,
        path,
        can,
        rates,
        firmware,
        firmware_limits,
        kinematics,
        limits,
        gripper,
        safety,
    )


def _parse_can(t: _Table) -> CanSettings:
    out = CanSettings(
        t.string("interface"), t.string("channel"), t.integer("bitrate", 10_000, 1_000_000)
    )
    t.done()
    return out


def _parse_rates(t: _Table) -> Rates:
    out = Rates(
        t.number("command_hz", positive=True, hi=1000.0), t.number("action_hz", positive=True)
    )
    if out.action_hz > out.command_hz:
        raise t.error("action_hz", "the action rate cannot exceed the command rate")
    t.done()
    return out


def _parse_version(t: _Table, key: str) -> FirmwareVersion:
    try:
        return FirmwareVersion.parse(t.string(key))
    except ValueError as exc:
        raise t.error(key, str(exc)) from None


def _parse_firmware(t: _Table) -> FirmwareSpec:
    out = FirmwareSpec(
        zero_convention=cast(_ZeroConvention, t.choice("zero_convention", ("new", "old"))),
        mit_layout=cast(Literal["v2", "v3"], t.choice("mit_layout", ("v2", "v3"))),
        min_version=_parse_version(t, "min_version"),
        below_version=_parse_version(t, "below_version"),
        mit_enabled=t.flag("mit_enabled"),
    )
    if not out.min_version < out.below_version:
        raise t.error("below_version", f"must be above min_version {out.min_version}")
    # The version range must not straddle a change of zero convention or MIT layout, else the
    # profile would accept firmware whose kinematics or MIT packing it does not describe.
    if out.zero_convention == "new" and out.min_version < NEW_ZERO_SINCE:
        raise t.error("min_version", f"the new zero convention needs firmware >= {NEW_ZERO_SINCE}")
    if out.zero_convention == "old" and out.below_version > NEW_ZERO_SINCE:
        raise t.error("below_version", f"the old zero convention ends at {NEW_ZERO_SINCE}")
    if out.mit_layout == "v3" and out.min_version < MIT_V3_SINCE:
        raise t.error("min_version", f"the v3 MIT layout needs firmware >= {MIT_V3_SINCE}")
    if out.mit_layout == "v2" and out.below_version > MIT_V3_SINCE:
        raise t.error("below_version", f"the v2 MIT layout ends at {MIT_V3_SINCE}")
    t.done()
    return out


def _parse_kinematics(t: _Table) -> KinematicsSpec:
    urdf = t.table("urdf")
    new_zero, old_zero = urdf.file("new_zero"), urdf.file("old_zero")
    urdf.done()
    out = KinematicsSpec(
        urdf_new_zero=new_zero,
        urdf_old_zero=old_zero,
        base_frame=t.string("base_frame"),
        flange_frame=t.string("flange_frame"),
        joint_names=t.strings("joint_names", N_JOINTS),
        tcp_xyz=t.vec3("tcp_xyz"),
        tcp_rpy=t.vec3("tcp_rpy"),
    )
    t.done()
    return out


def _parse_limits(t: _Table) -> JointLimits:
    lower = t.numbers("joint_min", N_JOINTS)
    upper = t.numbers("joint_max", N_JOINTS)
    margin = t.numbers("joint_margin", N_JOINTS, lo=0.0)
    for i in range(N_JOINTS):
        if not lower[i] < upper[i]:
            raise t.error("joint_max", f"entry {i}: {upper[i]} is not above joint_min {lower[i]}")
        if not lower[i] + margin[i] < upper[i] - margin[i]:
            raise t.error("joint_margin", f"entry {i}: the margin leaves no range")
    out = JointLimits(
        lower,
        upper,
        margin,
        velocity=t.numbers("velocity", N_JOINTS, positive=True),
        acceleration=t.numbers("acceleration", N_JOINTS, positive=True),
        jerk=t.numbers("jerk", N_JOINTS, positive=True),
    )
    t.done()
    return out


def _parse_firmware_limits(t: _Table, limits: JointLimits) -> FirmwareLimits:
    out = FirmwareLimits(
        write_at_configure=t.flag("write_at_configure"),
        max_speed=t.numbers("max_speed", N_JOINTS, hi=3.0, positive=True),
        max_acceleration=t.numbers("max_acceleration", N_JOINTS, hi=5.0, positive=True),
        crash_protection_level=t.integers("crash_protection_level", N_JOINTS, 0, 8),
    )
    # The firmware layer sits outside the smoothing limits; below them it would fight Ruckig.
    for i in range(N_JOINTS):
        if out.max_speed[i] < limits.velocity[i]:
            raise t.error("max_speed", f"entry {i}: below the smoothing velocity limit")
        if out.max_acceleration[i] < limits.acceleration[i]:
            raise t.error("max_acceleration", f"entry {i}: below the smoothing acceleration limit")
    t.done()
    return out


def _parse_gripper(t: _Table) -> GripperSpec:
    out = GripperSpec(
        width_min=t.number("width_min", lo=0.0),
        width_max=t.number("width_max", positive=True, hi=0.1),
        max_stroke_setting_mm=t.integer("max_stroke_setting_mm", 1, 255),
        effort=t.number("effort", lo=0.0, hi=5.0),
        effort_max=t.number("effort_max", lo=0.0, hi=5.0),
        velocity=t.number("velocity", positive=True),
        acceleration=t.number("acceleration", positive=True),
        jerk=t.number("jerk", positive=True),
        grasp_width_below=t.number("grasp_width_below", lo=0.0),
        empty_close_width=t.number("empty_close_width", lo=0.0),
    )
    if not out.width_min < out.width_max:
        raise t.error("width_max", "must be above width_min")
    if out.effort > out.effort_max:
        raise t.error("effort", f"above effort_max {out.effort_max}")
    if not out.empty_close_width < out.grasp_width_below <= out.width_max:
        raise t.error("grasp_width_below", "expected empty_close_width < it <= width_max")
    t.done()
    return out


def _parse_safety(
    t: _Table, limits: JointLimits, gripper: GripperSpec, rates: Rates
) -> SafetySettings:
    rest_pose = t.numbers("rest_pose", N_JOINTS)
    q = np.asarray(rest_pose)
    if np.any(q < limits.safe_lower) or np.any(q > limits.safe_upper):
        raise t.error("rest_pose", "outside the joint limits less their margin")
    rest_gripper = t.number("rest_gripper_width", gripper.width_min, gripper.width_max)

    boxes = []
    for box in t.tables("keep_out"):
        lower, upper = box.vec3("min"), box.vec3("max")
        if not all(a < b for a, b in zip(lower, upper, strict=True)):
            raise box.error("max", "every entry must be above min")
        boxes.append(KeepOutBox(box.string("name"), lower, upper))
        box.done()
    points = []
    for point in t.tables("checked_points"):
        points.append(CheckedPoint(point.string("name"), point.string("frame"), point.vec3("xyz")))
        point.done()

    reactions_table = t.table("fault_reactions")
    reactions = FaultReactions(
        **{
            name: FaultReaction(reactions_table.choice(name, _REACTIONS))
            for name in FaultReactions.__dataclass_fields__
        }
    )
    reactions_table.done()

    out = SafetySettings(
        step_clamp_joint=t.numbers("step_clamp_joint", N_JOINTS, positive=True),
        step_clamp_gripper=t.number("step_clamp_gripper", positive=True),
        command_timeout_s=t.number("command_timeout_s", positive=True),
        feedback_stale_timeout_s=t.number("feedback_stale_timeout_s", positive=True),
        hold_then_estop_s=t.number("hold_then_estop_s", positive=True),
        max_consecutive_send_failures=t.integer("max_consecutive_send_failures", 1),
        speed_percent=t.integer("speed_percent", 1, 100),
        rest_pose=rest_pose,
        rest_gripper_width=rest_gripper,
        rest_tolerance=t.number("rest_tolerance", positive=True),
        keep_out=tuple(boxes),
        checked_points=tuple(points),
        segment_samples=t.integer("segment_samples", 0, 100),
        fault_reactions=reactions,
    )
    # A per-tick clamp tighter than one tick at full smoothing speed would make the clamp, not
    # Ruckig, shape every motion.
    for i in range(N_JOINTS):
        if out.step_clamp_joint[i] < limits.velocity[i] * rates.command_dt:
            raise t.error("step_clamp_joint", f"entry {i}: below one tick at the velocity limit")
    if out.feedback_stale_timeout_s < 2 * rates.command_dt:
        raise t.error("feedback_stale_timeout_s", "shorter than two command ticks")
    t.done()
    return out


# ---------------------------------------------------------------------------------------------
# Camera profile.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoCrop:
    """Which part of a side-by-side stereo frame is the image the runtime uses."""

    eye: Literal["left", "right"]
    x: int
    y: int
    width: int
    height: int


@dataclass(frozen=True)
class CameraMount:
    """Pose of the camera's optical frame (OpenCV: x right, y down, z forward) in ``parent``."""

    parent: str  # a frame of the arm's URDF (base_link for a fixed camera, link6 for a wrist one)
    xyz: Vec3
    rpy: Vec3
    nominal: bool  # true: a design value, calibrate before trusting it for 3D


@dataclass(frozen=True)
class CameraProfile:
    """A camera as the runtime sees it: the image after any stereo crop, and its intrinsics."""

    name: str
    model: str
    role: Literal["third_person", "wrist"]
    source: Path
    device: str
    pixel_format: str
    frame_width: int  # what the device delivers (both eyes for a side-by-side stereo camera)
    frame_height: int
    rate_hz: float
    stereo: StereoCrop | None
    width: int  # the image the runtime uses (one eye)
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: FloatTuple  # k1, k2, p1, p2, k3 (OpenCV order)
    depth_enabled: bool
    mount: CameraMount

    @property
    def camera_matrix(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def crop(self, frame: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """The used image out of a device frame (the chosen eye of a side-by-side frame)."""
        if frame.shape[0] != self.frame_height or frame.shape[1] != self.frame_width:
            raise ValueError(
                f"camera {self.name}: frame is {frame.shape[1]}x{frame.shape[0]}, "
                f"expected {self.frame_width}x{self.frame_height}"
            )
        if self.stereo is None:
            return frame
        s = self.stereo
        return frame[s.y : s.y + s.height, s.x : s.x + s.width]


def load_camera_profile(name_or_path: str | os.PathLike[str]) -> CameraProfile:
    """Load ``hw_profiles/cameras/<name>.toml`` (or a path) into a :class:`CameraProfile`."""
    root, path = _open("camera", name_or_path)
    stream = root.table("stream")
    frame_w, frame_h = stream.integer("frame_width", 1), stream.integer("frame_height", 1)
    device, pixel_format = stream.string("device"), stream.string("pixel_format")
    rate_hz = stream.number("rate_hz", positive=True)
    stream.done()

    stereo: StereoCrop | None = None
    if root.has("stereo"):
        st = root.table("stereo")
        st.choice("layout", ("side_by_side",))
        eye = cast(Literal["left", "right"], st.choice("eye", ("left", "right")))
        x, y, w, h = st.integers("crop", 4, lo=0)
        if x + w > frame_w or y + h > frame_h or w == 0 or h == 0:
            raise st.error(
                "crop", f"[{x}, {y}, {w}, {h}] does not fit the {frame_w}x{frame_h} frame"
            )
        half = frame_w // 2
        if (eye == "left" and x + w > half) or (eye == "right" and x < half):
            raise st.error("crop", f"does not lie in the {eye} half of the side-by-side frame")
        stereo = StereoCrop(eye, x, y, w, h)
        st.done()
    image_w, image_h = (stereo.width, stereo.height) if stereo else (frame_w, frame_h)

    intr = root.table("intrinsics")
    width, height = intr.integer("width", 1), intr.integer("height", 1)
    if (width, height) != (image_w, image_h):
        raise intr.error(
            "width", f"intrinsics are for {width}x{height}, the image is {image_w}x{image_h}"
        )
    fx, fy = intr.number("fx", positive=True), intr.number("fy", positive=True)
    cx, cy = intr.number("cx", 0.0, float(width)), intr.number("cy", 0.0, float(height))
    distortion = intr.numbers("distortion", 5)
    intr.done()

    mount_t = root.table("mount")
    mount = CameraMount(
        mount_t.string("parent"), mount_t.vec3("xyz"), mount_t.vec3("rpy"), mount_t.flag("nominal")
    )
    mount_t.done()

    depth_enabled = root.flag("depth_enabled")
    out = CameraProfile(
        name=root.string("name"),
        model=root.string("model"),
        role=cast(Literal["third_person", "wrist"], root.choice("role", ("third_person", "wrist"))),
        source=path,
        device=device,
        pixel_format=pixel_format,
        frame_width=frame_w,
        frame_height=frame_h,
        rate_hz=rate_hz,
        stereo=stereo,
        width=width,
        height=height,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        distortion=distortion,
        depth_enabled=depth_enabled,
        mount=mount,
    )
    root.done()
    return out


# ---------------------------------------------------------------------------------------------
# Mobile base profile.
# ---------------------------------------------------------------------------------------------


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
    root, path = _open("base", name_or_path)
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
