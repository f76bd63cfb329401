"""What an evaluation episode is, and what evaluating one left: :class:`EpisodeSpec` (the plan's
plain data) and :class:`EpisodeRecord` (one (method, episode) pair as ``episodes.jsonl`` keeps it
and the reports count it).

Plain data only, no scene or model: the report reads records without loading the simulator.
``EpisodeRecord.to_json`` gives the results file's keys in the file's order, and ``from_json``
reads a line back, a missing ``closest_other_m``, ``first_close`` or ``missed_closes`` as null
(some results files in ``docs/results`` do not record those figures).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import TypeVar

from cueflow_rt._rust import CueflowError

T = TypeVar("T")


class RecordFormatError(CueflowError, ValueError):
    """A results line that is JSON but not an episode record (a field missing or mistyped)."""


class EvalTest(enum.Enum):
    TABLE = "table"  # the instructed bag, delivered or not (Table 2)
    CUE_SWAP = "cue_swap"  # the instruction names bag A, the cue marks bag B
    REACTIVITY = "reactivity"  # the instructed bag moves after System 2 grounded it


@dataclass(frozen=True)
class EpisodeSpec:
    setting: str  # "I", "II", "III"
    viewpoint: str  # "training", "mobile_base"
    seed: int  # the scene
    instruction: str  # the raw user instruction every method gets
    target: str  # the instructed bag's name (A)
    index: int  # position in the plan for this setting and viewpoint
    task: int = -1  # paper protocol: task, layout and prompt indices (-1 in random mode)
    layout: int = -1
    prompt: int = -1
    test: str = EvalTest.TABLE.value
    cue_target: str | None = None  # cue swap: the bag the cue marks (B)
    cue_instruction: str | None = None  # cue swap: System 2 grounds this for the cue
    move_after_steps: int | None = None  # reactivity: when the target moves
    move_distance_m: float = 0.0

    @property
    def key(self) -> str:
        return f"{self.test}/{self.viewpoint}/{self.setting}/{self.index:04d}/seed{self.seed}"

    @property
    def judged_target(self) -> str:
        """The bag whose delivery is a success: the cued bag in the cue-swap test."""
        return self.cue_target if self.cue_target is not None else self.target

    @property
    def cell(self) -> str:
        """The report's cell: "viewpoint/setting"."""
        return f"{self.viewpoint}/{self.setting}"

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: object) -> EpisodeSpec:
        if not isinstance(data, Mapping):
            raise RecordFormatError(f"an episode is a JSON object, not {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RecordFormatError(f"unknown episode fields {unknown}")
        try:
            spec = cls(**data)
        except TypeError as exc:  # a required field missing
            raise RecordFormatError(f"episode: {exc}") from exc
        for name, kind in (("setting", str), ("viewpoint", str), ("seed", int), ("index", int)):
            _check(name, getattr(spec, name), kind)
        return spec


@dataclass(frozen=True)
class CloseEvent:
    """The gripper's first close with nothing held, against the instructed bag's handle (the
    grasp rule asks for the TCP within 3 cm of it and the jaws within 35 deg of its thin side):
    tells a close beside the handle from one never made."""

    step: int  # the action step it closed in
    distance_m: float  # TCP to the handle's centre
    jaw_deg: float  # jaws against the handle's thin side (0: straddling it)
    height_m: float  # TCP above (+) or below (-) the handle's centre

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: object) -> CloseEvent:
        if not isinstance(data, Mapping):
            raise RecordFormatError(f"first_close: expected an object, got {data!r}")
        try:
            return cls(
                step=_check("first_close.step", data["step"], int),
                distance_m=_number("first_close.distance_m", data["distance_m"]),
                jaw_deg=_number("first_close.jaw_deg", data["jaw_deg"]),
                height_m=_number("first_close.height_m", data["height_m"]),
            )
        except KeyError as exc:
            raise RecordFormatError(f"first_close without the field {exc}") from exc


@dataclass(frozen=True)
class EpisodeRecord:
    """One (method, episode) pair, evaluated."""

    key: str  # "method|episode key": names the pair in the resumable results file
    method: str  # the row label
    episode: EpisodeSpec
    success: bool  # the judged bag delivered
    outcome: str | None  # the rollout's outcome; None where the method refused
    refusal: str | None  # why the method refused, if it did
    steps: int
    chunks: int
    closest_approach_m: float | None  # TCP to the instructed bag; None where it never moved
    closest_other_m: float | None  # TCP to the nearest other bag; None likewise
    first_grasp: str | None  # the first bag grasped
    delivered: tuple[str, ...]  # the bags delivered, in order
    moved: bool  # the reactivity test moved the instructed bag
    # None where the gripper never closed empty (or in files that predate the field).
    first_close: CloseEvent | None = None
    # Closes that caught nothing (2 or more: it opened again and retried); None in files that
    # predate the field.
    missed_closes: int | None = None

    def to_json(self) -> dict[str, object]:
        """The results line's object (JSON has no infinity: a never-reached bag is null; with no
        close, ``first_close`` is left out, as files that predate it read)."""
        line: dict[str, object] = {
            "key": self.key,
            "method": self.method,
            "episode": self.episode.to_dict(),
            "success": self.success,
            "outcome": self.outcome,
            "refusal": self.refusal,
            "steps": self.steps,
            "chunks": self.chunks,
            "closest_approach_m": self.closest_approach_m,
            "closest_other_m": self.closest_other_m,
            "first_grasp": self.first_grasp,
            "delivered": list(self.delivered),
            "moved": self.moved,
        }
        if self.first_close is not None:
            line["first_close"] = self.first_close.to_dict()
        if self.missed_closes is not None:
            line["missed_closes"] = self.missed_closes
        return line

    @classmethod
    def from_json(cls, data: object) -> EpisodeRecord:
        """A record from a results line's object; :class:`RecordFormatError` if it is none."""
        if not isinstance(data, Mapping):
            raise RecordFormatError(f"a record is a JSON object, not {type(data).__name__}")
        try:
            delivered = data["delivered"]
            _check("delivered", delivered, list)
            return cls(
                key=_check("key", data["key"], str),
                method=_check("method", data["method"], str),
                episode=EpisodeSpec.from_dict(data["episode"]),
                success=_check("success", data["success"], bool),
                outcome=_optional("outcome", data["outcome"], str),
                refusal=_optional("refusal", data["refusal"], str),
                steps=_check("steps", data["steps"], int),
                chunks=_check("chunks", data["chunks"], int),
                closest_approach_m=_metres("closest_approach_m", data["closest_approach_m"]),
                closest_other_m=_metres("closest_other_m", data.get("closest_other_m")),
                first_grasp=_optional("first_grasp", data["first_grasp"], str),
                delivered=tuple(_check("delivered", bag, str) for bag in delivered),
                moved=_check("moved", data["moved"], bool),
                first_close=_first_close(data.get("first_close")),
                missed_closes=_count("missed_closes", data.get("missed_closes")),
            )
        except KeyError as exc:
            raise RecordFormatError(f"a record without the field {exc}") from exc


def _check(name: str, value: object, kind: type[T]) -> T:
    # bool is an int in Python: an integer field must not take true/false, nor the reverse.
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise RecordFormatError(f"{name}: expected {kind.__name__}, got {value!r}")
    return value


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RecordFormatError(f"{name}: expected a number, got {value!r}")
    return float(value)


def _first_close(value: object) -> CloseEvent | None:
    return None if value is None else CloseEvent.from_dict(value)


def _count(name: str, value: object) -> int | None:
    count = _optional(name, value, int)
    if count is not None and count < 0:
        raise RecordFormatError(f"{name}: a count cannot be negative, got {count}")
    return count


def _optional(name: str, value: object, kind: type[T]) -> T | None:
    return None if value is None else _check(name, value, kind)


def _metres(name: str, value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordFormatError(f"{name}: expected a number or null, got {value!r}")
    return float(value)
