"""msgpack with numpy arrays, byte-compatible with openpi's `msgpack_numpy` (the openpi wire format).

An ndarray travels as {b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str, b"shape": shape},
a numpy scalar as {b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}. Object, void and
complex dtypes are refused in both directions: nothing here can carry pickle.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from cofact_client.arrays import ACCEPTED_KINDS, ArrayError, array_from_bytes, wire_dtype


class DecodeError(ValueError):
    """A frame that is not valid msgpack-numpy."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ACCEPTED_KINDS:
        raise ValueError(f"unsupported dtype {obj.dtype} (only bool, integer, float and string arrays are sent)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    try:
        if b"__ndarray__" in obj:
            data, shape = obj.get(b"data"), obj.get(b"shape")
            if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)):
                raise DecodeError("malformed ndarray: data must be bytes and shape a list")
            return array_from_bytes(data, wire_dtype(obj.get(b"dtype"), "ndarray"), shape, "ndarray")
        if b"__npgeneric__" in obj:
            return wire_dtype(obj.get(b"dtype"), "numpy scalar").type(obj[b"data"])
    except ArrayError as exc:
        raise DecodeError(str(exc)) from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
    """Decode one frame; raises DecodeError on anything that is not valid msgpack-numpy."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, strict_map_key=False)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"undecodable msgpack frame ({type(exc).__name__}: {exc})") from exc
