"""numpy <-> cofact.v1.Tensor (dtype string, shape, raw bytes)."""

from __future__ import annotations

import numpy as np

from cofact.v1 import policy_pb2

_REFUSED_KINDS = ("V", "O", "c")


class TensorError(ValueError):
    """A tensor message that cannot be an array (dtype, shape or byte count wrong)."""


def to_proto(array: np.ndarray) -> policy_pb2.Tensor:
    array = np.asarray(array)
    if array.dtype.kind in _REFUSED_KINDS:
        raise TensorError(f"unsupported dtype {array.dtype}")
    return policy_pb2.Tensor(dtype=array.dtype.str, shape=list(array.shape),
                             data=np.ascontiguousarray(array).tobytes())


def from_proto(tensor: policy_pb2.Tensor, name: str = "tensor") -> np.ndarray:
    try:
        dtype = np.dtype(tensor.dtype)
    except TypeError as exc:
        raise TensorError(f"{name}: unknown dtype {tensor.dtype!r}") from exc
    if dtype.kind in _REFUSED_KINDS:
        raise TensorError(f"{name}: refused dtype {dtype}")
    shape = tuple(tensor.shape)
    if any(s < 0 for s in shape):
        raise TensorError(f"{name}: negative dimension in shape {list(shape)}")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if expected != len(tensor.data):
        raise TensorError(f"{name}: shape {list(shape)} and dtype {dtype.str} need {expected} bytes, "
                          f"got {len(tensor.data)}")
    return np.frombuffer(tensor.data, dtype=dtype).reshape(shape)
