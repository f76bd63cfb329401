"""The wire format: msgpack with numpy arrays, compatible with openpi's ``msgpack_numpy``.

An array travels as a map ``{"__ndarray__": True, "data": <raw bytes>, "dtype": dtype.str,
"shape": [...]}``; a numpy scalar as ``{"__npgeneric__": True, "data": ..., "dtype": ...}``.
Object, void and complex dtypes are refused in both directions (no pickle fallback): a peer can
send data, never code. Robot side: this module needs only numpy and msgpack.

Decoding is bounded by :class:`WireLimits`: msgpack lets a few bytes stand for a Python object
(``0x90`` is an empty list, some 56 bytes once built), so a message well inside the byte cap
could still decode into gigabytes. The length caps refuse an oversized container or string at
its header, before anything is allocated, and the object budget counts the elements of every
container as it completes, so a message built of many small containers stops there too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from cueflow_rt._rust import CueflowError

# Byte budget for one message; bounds what a misbehaving peer can make us allocate.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024


class WireError(CueflowError, ValueError):
    """A message that is not valid cueflow/openpi msgpack-numpy, or one beyond the limits."""


@dataclass(frozen=True)
class WireLimits:
    """What one message may decode into. The defaults suit replies and metadata (a client
    trusts its server more); a server sizes its own from its observation spec
    (:meth:`cueflow_rt.runtime.spec.ObservationSpec.wire_limits`)."""

    max_str_len: int = 1024 * 1024
    max_bin_len: int = MAX_MESSAGE_BYTES
    max_array_len: int = 4096
    max_map_len: int = 4096
    max_ext_len: int = 0  # the format uses no msgpack extension types
    max_objects: int = 100_000  # containers plus their elements, the whole message


class _ObjectBudget:
    """Counts decoded containers and their elements; raises once the budget is spent."""

    def __init__(self, limit: int) -> None:
        self.limit, self.used = limit, 0

    def spend(self, count: int) -> None:
        self.used += count
        if self.used > self.limit:
            raise WireError(f"message decodes into more than {self.limit} objects")

    def on_map(self, obj: dict[Any, Any]) -> object:
        self.spend(1 + 2 * len(obj))
        return _decode(obj)

    def on_list(self, obj: list[Any]) -> list[Any]:
        self.spend(1 + len(obj))
        return obj


def _refuse_dtype(dtype: np.dtype[Any]) -> None:
    if dtype.kind in "OVc":
        raise WireError(f"dtype {dtype.str!r} cannot travel on the wire (object/void/complex)")


def _encode(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        _refuse_dtype(obj.dtype)
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _refuse_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict[Any, Any]) -> object:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = _getter(obj)
        dtype = np.dtype(get("dtype"))
        _refuse_dtype(dtype)
        shape = tuple(int(n) for n in get("shape"))
        data = get("data")
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if not isinstance(data, bytes | bytearray) or len(data) != expected:
            raise WireError(f"array of shape {shape} and dtype {dtype.str} needs {expected} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        get = _getter(obj)
        dtype = np.dtype(get("dtype"))
        _refuse_dtype(dtype)
        return _scalar(dtype, get("data"))
    return obj


def _scalar(dtype: np.dtype[Any], data: object) -> object:
    """``dtype.type(data)``, refusing a value the dtype cannot hold (numpy raises
    OverflowError for an int8 of 300, and only warns for some float overflows)."""
    if not isinstance(data, bool | int | float | bytes):
        raise WireError(f"numpy scalar of dtype {dtype.str} with {type(data).__name__} data")
    with np.errstate(over="raise", invalid="raise"):
        try:
            return dtype.type(data)
        except (OverflowError, FloatingPointError, ValueError, TypeError) as error:
            raise WireError(f"{data!r} does not fit dtype {dtype.str}") from error


def _getter(obj: dict[Any, Any]) -> Any:
    def get(key: str) -> Any:
        for k in (key.encode(), key):
            if k in obj:
                return obj[k]
        raise WireError(f"numpy map without {key!r}")

    return get


def pack(obj: object) -> bytes:
    """Serialize a message (nested dicts, lists, numbers, strings, numpy arrays)."""
    try:
        out: bytes = msgpack.packb(obj, default=_encode, use_bin_type=True)
    except TypeError as error:
        raise WireError(f"cannot serialize: {error}") from error
    return out


def unpack(data: bytes, limits: WireLimits | None = None) -> Any:
    """Parse a message within ``limits``; arrays come back read-only (views on the received
    bytes). Anything wrong with the message is a :class:`WireError`."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    limits = limits or WireLimits()
    budget = _ObjectBudget(limits.max_objects)
    try:
        return msgpack.unpackb(
            data,
            object_hook=budget.on_map,
            list_hook=budget.on_list,
            raw=False,
            strict_map_key=False,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_bin_len,
            max_array_len=limits.max_array_len,
            max_map_len=limits.max_map_len,
            max_ext_len=limits.max_ext_len,
        )
    except WireError:
        raise
    except Exception as error:  # msgpack, numpy or a hook: all mean a message we cannot read
        raise WireError(
            f"not a valid msgpack message: {type(error).__name__}: {_one_line(error)}"
        ) from None


def _one_line(error: BaseException, limit: int = 200) -> str:
    text = str(error).splitlines()[0] if str(error) else ""
    return text[:limit]
