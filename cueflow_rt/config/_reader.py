"""Reading profile files: names and paths, ``extends``, and typed field access whose errors name
the file, the table and the field."""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from cueflow_rt._rust import CueflowError

__all__ = [
    "N_JOINTS",
    "SCHEMA_VERSION",
    "FloatTuple",
    "ProfileError",
    "ProfileKind",
    "Table",
    "Vec3",
    "available_profiles",
    "open_profile",
    "profile_roots",
]

SCHEMA_VERSION = 1
N_JOINTS = 6
_REPO_PROFILES = Path(__file__).resolve().parents[2] / "hw_profiles"

FloatTuple = tuple[float, ...]
Vec3 = tuple[float, float, float]


class ProfileError(CueflowError, ValueError):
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


class Table:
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

    def table(self, key: str) -> Table:
        value = self._get(key)
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table [{self._name(key)}], got {_kind(value)}")
        return Table(value, self._name(key), self._origins, self.path_of(key))

    def tables(self, key: str) -> list[Table]:
        """An array of tables ``[[key]]``; absent means empty."""
        if key not in self._data:
            self._used.add(key)
            return []
        value = self._get(key)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"expected an array of tables [[{self._name(key)}]]")
        return [
            Table(v, f"{self._name(key)}[{i}]", self._origins, self.path_of(key))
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


def _check_range(table: Table, key: str, value: float, lo: float | None, hi: float | None) -> None:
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


ProfileKind = Literal["arm", "camera", "base"]


def _candidates(kind: ProfileKind, name: str) -> Iterator[Path]:
    for root in profile_roots():
        if kind == "arm":
            yield root / name / "arm.toml"
            yield root / f"{name}.toml"
        else:
            yield root / f"{kind}s" / f"{name}.toml"


def _resolve(kind: ProfileKind, name_or_path: str | os.PathLike[str]) -> Path:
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


def available_profiles(kind: ProfileKind) -> tuple[str, ...]:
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
    kind: ProfileKind, path: Path, seen: tuple[Path, ...] = ()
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


def open_profile(kind: ProfileKind, name_or_path: str | os.PathLike[str]) -> tuple[Table, Path]:
    path = _resolve(kind, name_or_path)
    data, origins = _load_merged(kind, path)
    root = Table(data, "", origins, path.resolve())
    root.integer("schema", SCHEMA_VERSION, SCHEMA_VERSION)
    found = root.string("kind")
    if found != kind:
        raise root.error("kind", f"this is a {found!r} profile, not a {kind!r} profile")
    return root, path.resolve()
