"""Typed reads of decoded frame fields.

The codec gives each field as a union (numbers, names, tuples, ``None`` for "unchanged");
these helpers check the one type a caller expects and fail loudly on anything else, so a
codec change cannot turn into a silent wrong reading.
"""

from __future__ import annotations

from collections.abc import Mapping

from cueflow_rt._rust import Frame, Reading

__all__ = ["flags", "number", "numbers", "optional_number", "text"]

Fields = Frame | Reading | Mapping[str, object]


def _get(source: Fields, key: str) -> object:
    return source[key]


def number(source: Fields, key: str) -> float:
    value = _get(source, key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"field {key!r}: expected a number, got {value!r}")
    return float(value)


def optional_number(source: Fields, key: str) -> float | None:
    """A number, or None where the frame says "leave unchanged" (0x7FFF)."""
    return None if _get(source, key) is None else number(source, key)


def text(source: Fields, key: str) -> str:
    value = _get(source, key)
    if not isinstance(value, str):
        raise TypeError(f"field {key!r}: expected a name, got {value!r}")
    return value


def flags(source: Fields, key: str) -> tuple[bool, ...]:
    value = _get(source, key)
    if not isinstance(value, tuple) or not all(isinstance(v, bool) for v in value):
        raise TypeError(f"field {key!r}: expected a tuple of flags, got {value!r}")
    return tuple(bool(v) for v in value)


def numbers(source: Fields, key: str) -> tuple[float, ...]:
    value = _get(source, key)
    if not isinstance(value, tuple) or any(isinstance(v, bool | str | bytes) for v in value):
        raise TypeError(f"field {key!r}: expected a tuple of numbers, got {value!r}")
    return tuple(float(v) for v in value)
