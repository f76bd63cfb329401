"""The wire format: msgpack with numpy arrays, compatible with openpi's ``msgpack_numpy``.

An array travels as a map ``{"__ndarray__": True, "data": <raw bytes>, "dtype": dtype.str,
"shape": [...]}``; a numpy scalar as ``{"__npgeneric__": True, "data": ..., "dtype": ...}``.
Object, void and complex dtypes are refused in both directions (no pickle fallback): a peer can
send data, never code. Robot side: this module needs only numpy and msgpack.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

# Byte budget for one message; bounds what a misbehaving peer can make us allocate.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024


class WireError(ValueError):
    """A message that is not valid cueflow/openpi msgpack-numpy."""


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
        return dtype.type(get("data"))
    return obj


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


def unpack(data: bytes) -> Any:
    """Parse a message; arrays come back read-only (views on the received bytes)."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as error:
        raise WireError(f"not a msgpack message: {error}") from error
