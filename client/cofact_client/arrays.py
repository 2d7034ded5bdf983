"""An ndarray from wire bytes, checked first: dtype, shape and byte count, all in Python integers.

Sizes are multiplied as Python ints because numpy's int64 arithmetic wraps around: a shape like
[2**62, 2**62, 4] would otherwise "need 0 bytes". Shared by the msgpack codec and the gRPC tensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

# What the wire accepts: plain booleans, integers, floats and non-empty fixed-width strings, one value per
# element (no structured, sub-array, variable-width or zero-width dtypes).
ACCEPTED_KINDS = ("b", "i", "u", "f", "S", "U")  # never object/void: nothing that could carry pickle
MAX_DIMS = 32
MAX_ELEMENTS = 2**48  # far above any real observation, far below where numpy's sizes overflow


class ArrayError(ValueError):
    """Bytes that cannot be the array they claim to be."""


def wire_dtype(text: Any, name: str = "array") -> np.dtype:
    """The numpy dtype named by a wire dtype string, if it is on the allow-list (ACCEPTED_KINDS)."""
    if not isinstance(text, (str, bytes)) or len(text) > 16:
        raise ArrayError(f"{name}: dtype must be a short string such as '<f4', got {text!r:.40}")
    try:
        dtype = np.dtype(text)
    except (TypeError, ValueError, SyntaxError) as exc:
        raise ArrayError(f"{name}: unknown dtype {text!r}") from exc
    if dtype.kind not in ACCEPTED_KINDS or dtype.shape or dtype.fields or dtype.itemsize == 0:
        raise ArrayError(f"{name}: refused dtype {text!r} (accepted: bool, integer, float and non-empty "
                         "fixed-width string arrays)")
    return dtype


def array_from_bytes(data: bytes, dtype: np.dtype, shape: Sequence[Any], name: str = "array") -> np.ndarray:
    """A read-only view of `data` as `shape`, after checking that the byte count matches exactly."""
    dims = list(shape)
    if len(dims) > MAX_DIMS:
        raise ArrayError(f"{name}: {len(dims)} dimensions, at most {MAX_DIMS} are accepted")
    if any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in dims):
        raise ArrayError(f"{name}: malformed shape {dims} (dimensions must be non-negative integers)")
    # numpy refuses a shape whose non-zero dimensions overflow int64 even when one dimension is 0
    if math.prod(max(d, 1) for d in dims) > MAX_ELEMENTS:
        raise ArrayError(f"{name}: shape {dims} is too large")
    expected = math.prod(dims) * dtype.itemsize
    if expected != len(data):
        raise ArrayError(f"{name}: shape {dims} and dtype {dtype.str} need {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(dims)


def numeric_array(value: Any, name: str, dtype: Any = None, shape: Sequence[int] | None = None) -> np.ndarray:
    """`value` (an ndarray or nested lists of numbers) as an ndarray of numbers, or ArrayError naming `name`:
    the one conversion every value taken from the wire goes through (np.asarray raises on ragged lists).
    With `shape`, nested lists are checked against it before they are converted, in time bounded by the shape
    (converting a list costs about a microsecond an item)."""
    if isinstance(value, (str, bytes, dict)):
        raise ArrayError(f"{name}: expected an array of numbers, got {type(value).__name__}")
    if shape is not None and isinstance(value, (list, tuple)):
        _check_list_shape(value, list(shape), name, list(shape))
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ArrayError(f"{name}: expected an array of numbers, not ragged ({' '.join(str(exc).split())[:120]})"
                         ) from None
    if arr.dtype.kind not in "biuf" or arr.ndim > MAX_DIMS:
        raise ArrayError(f"{name}: expected an array of numbers, got dtype {arr.dtype}")
    return arr


def _check_list_shape(value: list | tuple, shape: list[int], name: str, whole: list[int]) -> None:
    """Each level of nested lists has the length `shape` says, and holds no lists below its last level."""
    if not shape:
        raise ArrayError(f"{name}: expected shape {whole}, got lists nested deeper")
    if len(value) != shape[0]:
        raise ArrayError(f"{name}: expected shape {whole}, got a list of {len(value)} items")
    for item in value:
        if isinstance(item, (list, tuple)):
            _check_list_shape(item, shape[1:], name, whole)
        elif len(shape) > 1:
            raise ArrayError(f"{name}: expected shape {whole}, got a number where a list of {shape[1]} belongs")
