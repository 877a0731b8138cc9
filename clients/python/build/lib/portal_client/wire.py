"""openpi's wire format: msgpack with numpy arrays as maps (what ``openpi_client.msgpack_numpy``
writes), for policies served through ``portal-client serve-policy``.

An array is ``{b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": dtype.str, b"shape": shape}``
and a numpy scalar ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``. Object,
complex and void arrays are refused both ways: nothing here unpickles.
"""

from __future__ import annotations

import functools

import msgpack
import numpy as np

_REFUSED = ("O", "V", "c")


def _encode(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED:
        raise ValueError(f"arrays of dtype {obj.dtype} cannot be sent (object, void and complex are refused)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _key(obj: dict, name: str):
    return obj.get(name.encode(), obj.get(name))


def _decode(obj: dict):
    if _key(obj, "__ndarray__") is True:
        dtype = np.dtype(_key(obj, "dtype"))
        if dtype.kind in _REFUSED:
            raise ValueError(f"arrays of dtype {dtype} are refused")
        shape = tuple(_key(obj, "shape"))
        data = _key(obj, "data")
        if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
            raise ValueError(f"an array of shape {shape} and dtype {dtype} does not match its {len(data)} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _key(obj, "__npgeneric__") is True:
        dtype = np.dtype(_key(obj, "dtype"))
        if dtype.kind in _REFUSED:
            raise ValueError(f"scalars of dtype {dtype} are refused")
        return dtype.type(_key(obj, "data"))
    return obj


packb = functools.partial(msgpack.packb, default=_encode)
unpackb = functools.partial(msgpack.unpackb, object_hook=_decode)
