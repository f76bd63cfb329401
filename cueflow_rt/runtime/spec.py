"""What a server declares in its metadata: the observation it accepts and the actions it returns.

Any client can build a valid observation from an :class:`ObservationSpec`; the robot bridge checks
an :class:`ActionSpec` against its own profile before it moves (joint order, units, rates, zero
convention). Both are frozen dataclasses that travel as plain dicts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cueflow_rt._rust import CueflowError
from cueflow_rt.runtime.wire import MAX_MESSAGE_BYTES, WireLimits

# The PiPER action layout every cueflow checkpoint uses: 6 joint positions, then the gripper.
PIPER_JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")


# What an observation may carry beyond its spec's entries: numpy-array maps (4 entries each),
# scalar fields (``task/done``, ``rtc/*``), and room for an openpi client's extra keys.
_EXTRA_KEYS = 32
_MAX_TEXT_BYTES = 64 * 1024  # a prompt, a task id
_MAX_DIMS = 32  # numpy's own limit on dimensions (64 in numpy 2; no observation needs more)


class ObservationError(CueflowError, ValueError):
    """An observation that does not match the server's observation spec."""


@dataclass(frozen=True)
class FieldSpec:
    """One observation entry: an array of this dtype and shape (``-1`` = any size there, but
    not zero: no entry is meaningful empty, and an empty image is what fails deep inside
    image code)."""

    shape: tuple[int, ...]
    dtype: str
    finite: bool = True  # float arrays must hold no NaN or infinity

    def max_bytes(self) -> int:
        """The most bytes a message may carry for this entry: its elements in the widest dtype
        the wire takes (8 bytes), so a wrong dtype still reaches :meth:`check` and gets its
        own error; a whole message when a dimension is open."""
        if any(n < 0 for n in self.shape):
            return MAX_MESSAGE_BYTES
        return int(np.prod(self.shape, dtype=np.int64)) * 8

    def check(self, key: str, value: object) -> None:
        if not isinstance(value, np.ndarray):
            raise ObservationError(f"{key}: expected a numpy array, got {type(value).__name__}")
        if value.dtype != np.dtype(self.dtype):
            raise ObservationError(f"{key}: expected dtype {self.dtype}, got {value.dtype}")
        if len(value.shape) != len(self.shape) or any(
            got != want if want != -1 else got < 1
            for want, got in zip(self.shape, value.shape, strict=True)
        ):
            raise ObservationError(f"{key}: expected shape {self.shape}, got {value.shape}")
        if self.finite and value.dtype.kind == "f" and not np.isfinite(value).all():
            raise ObservationError(f"{key}: contains NaN or infinity")


@dataclass(frozen=True)
class ObservationSpec:
    arrays: dict[str, FieldSpec]
    text: tuple[str, ...] = ("prompt",)  # string entries, e.g. the instruction
    optional: tuple[str, ...] = ()  # keys that may be absent
    # An optional entry that means something only with these other keys (scalar fields the
    # spec does not describe, e.g. ``rtc/leftover`` needs ``rtc/delay_steps``).
    requires: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def check(self, obs: object) -> dict[str, Any]:
        """The observation, validated; raises :class:`ObservationError` naming the first problem."""
        if not isinstance(obs, dict):
            raise ObservationError(f"an observation is a map, got {type(obs).__name__}")
        for key, spec in self.arrays.items():
            if key in obs:
                spec.check(key, obs[key])
            elif key not in self.optional:
                raise ObservationError(f"missing {key!r}")
        for key in self.text:
            if key in obs and not isinstance(obs[key], str):
                raise ObservationError(f"{key}: expected a string, got {type(obs[key]).__name__}")
            if key not in obs and key not in self.optional:
                raise ObservationError(f"missing {key!r}")
        for key, needed in self.requires.items():
            missing = [k for k in needed if k not in obs]
            if key in obs and missing:
                raise ObservationError(f"{key} needs {missing[0]!r}")
        return obs

    def wire_limits(self) -> WireLimits:
        """The decoding limits for a message meant to be one of these observations: its maps
        hold the spec's keys (plus a few), its lists are array shapes, its largest binary is
        the largest array (a message's worth when a dimension is open)."""
        keys = len(self.arrays) + len(self.text) + _EXTRA_KEYS
        return WireLimits(
            max_str_len=_MAX_TEXT_BYTES,
            max_bin_len=max((s.max_bytes() for s in self.arrays.values()), default=0),
            max_array_len=max([_MAX_DIMS, *(len(s.shape) for s in self.arrays.values())]),
            max_map_len=keys,
            max_objects=8 * keys + 4 * _MAX_DIMS,
        )

    def example(self) -> dict[str, Any]:
        """A valid observation of zeros (``-1`` dimensions become 1), for clients and tests:
        every array, except the optional ones that need fields the spec cannot build."""
        obs: dict[str, Any] = {
            key: np.zeros(tuple(max(n, 1) for n in spec.shape), dtype=spec.dtype)
            for key, spec in self.arrays.items()
            if not (key in self.optional and key in self.requires)
        }
        obs.update(dict.fromkeys(self.text, ""))
        return obs

    def to_dict(self) -> dict[str, Any]:
        return {
            "arrays": {
                k: {"shape": list(s.shape), "dtype": s.dtype, "finite": s.finite}
                for k, s in self.arrays.items()
            },
            "text": list(self.text),
            "optional": list(self.optional),
            "requires": {k: list(v) for k, v in self.requires.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObservationSpec:
        arrays = {
            k: FieldSpec(tuple(int(n) for n in v["shape"]), str(v["dtype"]), bool(v["finite"]))
            for k, v in d["arrays"].items()
        }
        requires = {k: tuple(v) for k, v in d.get("requires", {}).items()}  # older servers: none
        return cls(arrays, tuple(d["text"]), tuple(d["optional"]), requires)


@dataclass(frozen=True)
class ActionSpec:
    """The meaning of the numbers in ``actions``: a bridge refuses a server whose spec differs."""

    joint_names: tuple[str, ...]
    units: tuple[str, ...]  # per action dimension, e.g. "rad" for joints, "m" for the gripper
    action_rate_hz: float
    horizon: int
    zero_convention: str  # "new" (fw >= S-V1.6-3) or "old": the DH zero the policy was trained in
    gripper_unit: str = "m_stroke"  # opening between the fingers, metres
    normalization: str = "none"  # the server un-normalizes: actions leave it in `units`
    trained_in: str = "sim"  # "sim" or "real": a sim checkpoint on a real arm needs an override
    # s: steps of each chunk the checkpoint was trained and evaluated to execute before the next
    # observation; None when the server does not say (a bridge then uses horizon // 2).
    execution_horizon: int | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def mismatches(self, expected: ActionSpec) -> list[str]:
        """Human-readable differences that make these actions unsafe to execute as `expected`."""
        problems = []
        for name in ("joint_names", "units", "zero_convention", "gripper_unit", "normalization"):
            mine, theirs = getattr(self, name), getattr(expected, name)
            if mine != theirs:
                problems.append(f"{name}: server sends {mine!r}, robot expects {theirs!r}")
        if not math.isclose(self.action_rate_hz, expected.action_rate_hz, rel_tol=1e-6):
            problems.append(
                f"action_rate_hz: server {self.action_rate_hz}, robot {expected.action_rate_hz}"
            )
        return problems

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["joint_names"], d["units"] = list(self.joint_names), list(self.units)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionSpec:
        return cls(
            joint_names=tuple(d["joint_names"]),
            units=tuple(d["units"]),
            action_rate_hz=float(d["action_rate_hz"]),
            horizon=int(d["horizon"]),
            zero_convention=str(d["zero_convention"]),
            gripper_unit=str(d["gripper_unit"]),
            normalization=str(d["normalization"]),
            trained_in=str(d["trained_in"]),
            execution_horizon=_optional_int(d.get("execution_horizon")),
            extras=dict(d.get("extras", {})),
        )


def _optional_int(value: Any) -> int | None:
    return None if value is None else int(value)
