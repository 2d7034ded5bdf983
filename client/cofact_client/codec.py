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


def unpackb(data: bytes, max_items: int | None = None) -> Any:
    """Decode one frame; raises DecodeError on anything that is not valid msgpack-numpy.

    With `max_items`, a frame whose lists and maps hold more than that many items in all is refused after
    decoding at most about twice that many (a longer single list or map on its header alone): what decoding a
    frame costs is then bounded by what a request can hold, not by the frame's size in bytes (8 MB of one-byte
    integers is 8 million Python objects)."""
    if max_items is None:
        hooks: dict[str, Any] = {"object_hook": _unpack_hook}
    else:
        left = [max_items]

        def count(n: int) -> None:
            left[0] -= n
            if left[0] < 0:
                raise DecodeError(f"frame refused: its lists and maps hold more than {max_items} items in all, "
                                  "more than any request carries")

        def list_hook(items: list) -> list:
            count(len(items))
            return items

        def object_hook(obj: dict) -> Any:
            count(len(obj))
            return _unpack_hook(obj)

        hooks = {"object_hook": object_hook, "list_hook": list_hook, "max_array_len": max_items,
                 "max_map_len": max_items}
    try:
        return msgpack.unpackb(data, strict_map_key=False, **hooks)
    except DecodeError:
        raise
    except ValueError as exc:
        if max_items is not None and "exceeds max_" in str(exc):  # msgpack's own refusal on a container's header
            raise DecodeError(f"frame refused: a list or map longer than any request carries ({exc})") from None
        raise DecodeError(f"undecodable msgpack frame ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"undecodable msgpack frame ({type(exc).__name__}: {exc})") from exc
