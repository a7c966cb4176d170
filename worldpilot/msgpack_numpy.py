"""NumPy arrays over msgpack, in the wire format openpi's `openpi_client.msgpack_numpy` uses.

An array travels as a map `{"__ndarray__": True, "data": <raw bytes>, "dtype": dtype.str, "shape": [...]}` and
a NumPy scalar as `{"__npgeneric__": True, "data": <python value>, "dtype": dtype.str}`. Like openpi we write
the four keys as msgpack *bin* (Python bytes), so openpi's decoder, which looks for `b"__ndarray__"`, reads our
messages; we read both bin and str keys, so hand-written clients in other languages may use either.

Only plain numeric dtypes (bool, int, uint, float) cross the wire: object, structured and complex arrays are
refused when packing and when unpacking, and a declared shape must match the byte count. `unpackb(...,
strict=False)` turns a malformed array into an `InvalidArray` placeholder instead of raising, so the server can
say which field was bad. Imports only numpy and msgpack (the light client depends on this).
"""

from __future__ import annotations

import functools
import math

import msgpack
import numpy as np

_ALLOWED_KINDS = "biuf"  # bool, signed int, unsigned int, float
_NDARRAY, _NPGENERIC, _DATA, _DTYPE, _SHAPE = b"__ndarray__", b"__npgeneric__", b"data", b"dtype", b"shape"


class InvalidArray:
    """Stands in for an array map that could not be decoded (`unpackb(strict=False)`); `reason` says why."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason

    def __repr__(self) -> str:
        return f"InvalidArray({self.reason!r})"


def pack_array(obj):
    """msgpack `default=` hook: NumPy arrays and scalars to their maps; anything else is refused by msgpack."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in _ALLOWED_KINDS:
        raise ValueError(f"unsupported dtype for msgpack_numpy: {obj.dtype} (only bool/int/uint/float)")
    if isinstance(obj, np.ndarray):
        return {_NDARRAY: True, _DATA: np.ascontiguousarray(obj).tobytes(), _DTYPE: obj.dtype.str,
                _SHAPE: list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_NPGENERIC: True, _DATA: obj.item(), _DTYPE: obj.dtype.str}
    return obj


def _get(obj: dict, key: bytes):
    """A map entry under a bin key or its str spelling."""
    if key in obj:
        return obj[key]
    return obj.get(key.decode())


def _decode_array(obj: dict) -> np.ndarray:
    dtype = np.dtype(_as_str(_get(obj, _DTYPE)))
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None:
        raise ValueError(f"unsupported dtype {dtype.str!r} (only bool/int/uint/float)")
    shape = _get(obj, _SHAPE)
    if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise ValueError(f"shape must be a list of non-negative ints, found {shape!r:.60}")
    data = _get(obj, _DATA)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be raw bytes, found {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise ValueError(f"shape {list(shape)} of {dtype.str} needs {expected} bytes, found {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _decode_generic(obj: dict) -> np.generic:
    dtype = np.dtype(_as_str(_get(obj, _DTYPE)))
    if dtype.kind not in _ALLOWED_KINDS:
        raise ValueError(f"unsupported dtype {dtype.str!r} (only bool/int/uint/float)")
    return dtype.type(_get(obj, _DATA))


def _as_str(x) -> str:
    if isinstance(x, bytes):
        return x.decode()
    if not isinstance(x, str):
        raise TypeError(f"dtype must be a string such as '<f4', found {type(x).__name__}")
    return x


def unpack_array(obj, strict: bool = True):
    """msgpack `object_hook`: array and scalar maps back to NumPy (read-only views of the message buffer)."""
    if _get(obj, _NDARRAY) is True:
        decode = _decode_array
    elif _get(obj, _NPGENERIC) is True:
        decode = _decode_generic
    else:
        return obj
    try:
        return decode(obj)
    except (ValueError, TypeError, KeyError) as err:
        if strict:
            raise ValueError(f"malformed array map: {err}") from err
        return InvalidArray(str(err))


Packer = functools.partial(msgpack.Packer, default=pack_array)


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=pack_array)


def unpackb(data: bytes, strict: bool = True):
    """Decode one message. Map keys may be str or bin (bin keys come back as bytes, as in openpi)."""
    return msgpack.unpackb(data, object_hook=functools.partial(unpack_array, strict=strict))
