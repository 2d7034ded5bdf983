"""numpy <-> cofact.v1.Tensor (dtype string, shape, raw bytes)."""

from __future__ import annotations

import numpy as np

from cofact.v1 import policy_pb2
from cofact_client.arrays import ACCEPTED_KINDS, ArrayError, array_from_bytes, wire_dtype


class TensorError(ValueError):
    """A tensor message that cannot be an array (dtype, shape or byte count wrong)."""


def to_proto(array: np.ndarray) -> policy_pb2.Tensor:
    array = np.asarray(array)
    if array.dtype.kind not in ACCEPTED_KINDS:
        raise TensorError(f"unsupported dtype {array.dtype}")
    return policy_pb2.Tensor(dtype=array.dtype.str, shape=list(array.shape),
                             data=np.ascontiguousarray(array).tobytes())


def from_proto(tensor: policy_pb2.Tensor, name: str = "tensor") -> np.ndarray:
    try:
        return array_from_bytes(tensor.data, wire_dtype(tensor.dtype, name), tensor.shape, name)
    except ArrayError as exc:
        raise TensorError(str(exc)) from None
