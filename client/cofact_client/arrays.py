"""An ndarray from wire bytes, checked first: dtype, shape and byte count, all in Python integers.

Sizes are multiplied as Python ints because numpy's int64 arithmetic wraps around: a shape like
[2**62, 2**62, 4] would otherwise "need 0 bytes". Shared by the msgpack codec and the gRPC tensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

REFUSED_KINDS = ("V", "O", "c")  # void, object, complex: nothing that could carry pickle
MAX_DIMS = 32
MAX_ELEMENTS = 2**48  # far above any real observation, far below where numpy's sizes overflow


class ArrayError(ValueError):
    """Bytes that cannot be the array they claim to be."""


def wire_dtype(text: Any, name: str = "array") -> np.dtype:
    """The numpy dtype named by a wire dtype string; object/void/complex are refused."""
    try:
        dtype = np.dtype(text)
    except TypeError as exc:
        raise ArrayError(f"{name}: unknown dtype {text!r}") from exc
    if dtype.kind in REFUSED_KINDS:
        raise ArrayError(f"{name}: refused dtype {dtype} (object/void/complex arrays are not accepted)")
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
