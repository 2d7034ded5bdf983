"""Checking one decoded request against what the checkpoint needs, before it is queued.

Every problem is a RequestError naming the field; nothing here touches the model, so a bad
request costs its sender an error and nobody else anything.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cofact_client.arrays import ArrayError, numeric_array
from cofact_client.rtc_inputs import InvalidRTC
from cofact_client.vocabulary import COFACT_FIELDS, COFACT_KEY, PROMPT_KEY
from cofact_server.model.checkpoints import key_maps
from cofact_server.model.params import CofactParams, InvalidParams

MAX_PROMPT_CHARS = 2000
MAX_IMAGE_SIDE = 4096


class RequestError(ValueError):
    """A request that cannot be served as sent. `code` is the gRPC status name it maps to."""

    def __init__(self, message: str, code: str = "INVALID_ARGUMENT"):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class InputSpec:
    """What a request must carry: wire keys mapped onto the checkpoint's input features."""

    image_keys: dict[str, str]  # wire key -> image feature key
    state_key: tuple[str, str]  # (wire key, feature key)
    state_dim: int
    empty_images: tuple[str, ...] = ()  # image features no request feeds: padded and masked as lerobot does
    action_dim: int = 0  # what RTC prefix actions are checked against (0: not known, RTC inputs are refused)
    chunk_size: int = 0
    image_resolution: tuple[int, int] = (0, 0)  # (height, width) images are resized to with padding (0: not known)

    @property
    def max_wire_items(self) -> int:
        """List items and map entries one request can hold in all (its keys, cofact fields, each array's map and
        shape, the state as a list, the RTC prefix actions as nested lists), with room to spare: the bound a frame
        is decoded under."""
        return 4096 + self.state_dim + self.chunk_size * (self.action_dim + 1)

    @property
    def wire_keys(self) -> dict[str, str]:
        return {**self.image_keys, self.state_key[0]: self.state_key[1]}

    @classmethod
    def for_checkpoint(cls, image_features: list[str], state_dim: int, key_map: Mapping[str, str | None],
                       action_dim: int = 0, chunk_size: int = 0, image_resolution: tuple[int, int] = (0, 0)
                       ) -> InputSpec:
        """From a key map (key_maps.py), resolved by the caller (a server: its ServingPlan). Raises KeyMapError
        naming what does not fit."""
        images, empty, state = key_maps.split_key_map(key_map, list(image_features))
        return cls(images, state, state_dim, empty, action_dim, chunk_size, tuple(image_resolution))


def parse_request(spec: InputSpec, obs: Any, defaults: CofactParams) -> tuple[dict[str, Any], CofactParams]:
    """-> (an observation keyed by feature names plus "task", the request's CofactParams)."""
    if not isinstance(obs, Mapping):
        raise RequestError(f"the request must be a map of observation keys, got {type(obs).__name__}")
    out: dict[str, Any] = {}
    for wire, feature in spec.image_keys.items():
        out[feature] = _image(wire, obs.get(wire), spec.image_resolution)
    wire, feature = spec.state_key
    out[feature] = _state(wire, obs.get(wire), spec.state_dim)
    out["task"] = _prompt(obs.get(PROMPT_KEY))
    overrides = obs.get(COFACT_KEY)
    if overrides is not None and not isinstance(overrides, Mapping):
        raise RequestError(f"{COFACT_KEY}: expected a map of {'/'.join(COFACT_FIELDS)}, got {type(overrides).__name__}")
    try:
        params = defaults.updated(overrides)
        if params.rtc is not None:
            params.rtc.check(spec.action_dim, spec.chunk_size)
    except (InvalidParams, InvalidRTC, TypeError) as exc:
        raise RequestError(str(exc)) from exc
    return out, params


def _image(key: str, value: Any, resolution: tuple[int, int] = (0, 0)) -> np.ndarray:
    if value is None:
        raise RequestError(f"{key}: missing (an image, uint8 [H, W, 3])")
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{key}: expected an ndarray image, got {type(value).__name__}")
    if value.ndim != 3 or 3 not in (value.shape[0], value.shape[-1]):
        raise RequestError(f"{key}: expected shape [H, W, 3] or [3, H, W], got {list(value.shape)}")
    side = value.shape[:2] if value.shape[-1] == 3 else value.shape[1:]
    if min(side) < 8 or max(side) > MAX_IMAGE_SIDE:
        raise RequestError(f"{key}: image sides must be between 8 and {MAX_IMAGE_SIDE}, got {list(side)}")
    if all(resolution) and min(_resized(side, resolution)) < 1:  # it would fail the whole batch it joined
        raise RequestError(f"{key}: a {side[0]}x{side[1]} image resized with padding to the model's "
                           f"{resolution[0]}x{resolution[1]} would have a side of 0 pixels; send an image whose "
                           f"aspect ratio is at most about {min(resolution)}:1")
    if value.dtype == np.uint8:
        return value
    if value.dtype in (np.float32, np.float64):
        if not np.isfinite(value).all() or value.min() < 0.0 or value.max() > 1.0:
            raise RequestError(f"{key}: float images must be finite and in [0, 1]")
        return value
    raise RequestError(f"{key}: expected dtype uint8 (or float32 in [0, 1]), got {value.dtype}")


def _resized(side: tuple[int, int], resolution: tuple[int, int]) -> tuple[int, int]:
    """The size lerobot's resize_with_pad_torch gives an image of `side` (height, width) before padding."""
    ratio = max(side[1] / resolution[1], side[0] / resolution[0])
    return int(side[0] / ratio), int(side[1] / ratio)


def _state(key: str, value: Any, dim: int) -> np.ndarray:
    if value is None:
        raise RequestError(f"{key}: missing (the robot state, {dim} floats)")
    try:
        arr = numeric_array(value, key, shape=(dim,))  # a list's length is checked before it is converted
    except ArrayError as exc:
        raise RequestError(str(exc)) from None
    if arr.dtype.kind not in "fiu":
        raise RequestError(f"{key}: expected numbers, got dtype {arr.dtype}")
    if arr.shape != (dim,):
        raise RequestError(f"{key}: expected shape [{dim}], got {list(arr.shape)}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise RequestError(f"{key}: contains NaN or inf")
    return arr


def _prompt(value: Any) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    if not isinstance(value, str) or not value.strip():
        raise RequestError(f"{PROMPT_KEY}: missing or empty (the language instruction)")
    if len(value) > MAX_PROMPT_CHARS:
        raise RequestError(f"{PROMPT_KEY}: longer than {MAX_PROMPT_CHARS} characters")
    return value
