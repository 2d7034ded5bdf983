"""Which wire key feeds which of a checkpoint's input features: named presets, custom JSON, defaults.

A key map is a JSON object {wire key: feature}. A feature may be left empty by naming it with
`null` ({"observation.images.right_wrist_0_rgb": null}): no request carries it, and lerobot's
pi0.5 feeds it as it feeds a missing camera (an image of -1 after normalisation, its image mask
False, so no token attends to it). lerobot's own `empty_camera_N` features are always empty.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

STATE_FEATURE = "observation.state"
EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"
# openpi's LIBERO client keys (examples/libero/main.py)
LIBERO_IMAGE, LIBERO_WRIST, LIBERO_STATE = "observation/image", "observation/wrist_image", "observation/state"

# Named presets: openpi LIBERO keys onto the features of lerobot's published pi0.5 checkpoints.
PRESETS: dict[str, dict[str, str | None]] = {
    # lerobot/pi05_libero (and pi05_libero_base): agent view, wrist view (plus lerobot's empty_camera_0)
    "pi05_libero": {LIBERO_IMAGE: "observation.images.image", LIBERO_WRIST: "observation.images.image2",
                    LIBERO_STATE: STATE_FEATURE},
    # lerobot/pi05_base: three cameras; a one-arm client has no right wrist camera, so it stays empty
    "pi05_base": {LIBERO_IMAGE: "observation.images.base_0_rgb", LIBERO_WRIST: "observation.images.left_wrist_0_rgb",
                  "observation.images.right_wrist_0_rgb": None, LIBERO_STATE: STATE_FEATURE},
}


class KeyMapError(ValueError):
    """A key map that does not fit the checkpoint; the message names the key or feature."""


def parse_key_map(spec: str | None) -> dict[str, str | None] | None:
    """--key-map: a preset name, a JSON object, or a JSON file; None stays None (the checkpoint's default)."""
    if spec is None or not spec.strip():
        return None
    if spec in PRESETS:
        return dict(PRESETS[spec])
    text = spec
    if not spec.lstrip().startswith("{") and Path(spec).is_file():
        text = Path(spec).read_text()
    try:
        mapping = json.loads(text)
    except json.JSONDecodeError as exc:
        raise KeyMapError(f"--key-map: {spec[:60]!r} is neither a preset ({', '.join(PRESETS)}) nor valid JSON "
                          f"({exc.msg} at character {exc.pos})") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str))
                                                for k, v in mapping.items()):
        raise KeyMapError('--key-map: expected a JSON object of wire key -> feature name (or null for an empty '
                          'camera), e.g. {"observation/image": "observation.images.base_0_rgb"}')
    return mapping


def preset_for(image_features: list[str]) -> str | None:
    """The preset whose features are exactly the checkpoint's cameras (lerobot's empty cameras aside)."""
    cameras = {f for f in image_features if not f.startswith(EMPTY_CAMERA_PREFIX)}
    for name, mapping in PRESETS.items():
        named = {v if v is not None else k for k, v in mapping.items()} - {STATE_FEATURE}
        if named == cameras:
            return name
    return None


def default_key_map(image_features: list[str]) -> dict[str, str | None]:
    """A matching preset, else openpi's LIBERO keys onto the first two cameras and observation/image_N beyond."""
    name = preset_for(image_features)
    if name is not None:
        return dict(PRESETS[name])
    cameras = [f for f in image_features if not f.startswith(EMPTY_CAMERA_PREFIX)]
    wire = [LIBERO_IMAGE, LIBERO_WRIST] + [f"observation/image_{i}" for i in range(2, len(cameras))]
    return {**dict(zip(wire, cameras)), LIBERO_STATE: STATE_FEATURE}


def split_key_map(mapping: Mapping[str, str | None], image_features: list[str]
                  ) -> tuple[dict[str, str], tuple[str, ...], tuple[str, str]]:
    """-> ({wire key: image feature}, empty image features, (state wire key, state feature)), or KeyMapError."""
    features = set(image_features) | {STATE_FEATURE}
    images: dict[str, str] = {}
    empty: list[str] = [f for f in image_features if f.startswith(EMPTY_CAMERA_PREFIX)]
    states: list[tuple[str, str]] = []
    for wire, feature in mapping.items():
        if feature is None:  # {"feature": null}: that camera stays empty
            if wire not in image_features:
                raise KeyMapError(f"key map: {wire!r} is set to null, but only an image feature can be left empty "
                                  f"(the checkpoint's: {sorted(image_features)})")
            empty.append(wire)
        elif feature not in features:
            raise KeyMapError(f"key map: {wire!r} -> {feature!r}, which is not a feature of this checkpoint "
                              f"(it has {sorted(features)})")
        elif feature == STATE_FEATURE:
            states.append((wire, feature))
        elif feature in images.values():
            raise KeyMapError(f"key map: {feature!r} is fed by two wire keys")
        else:
            images[wire] = feature
    both = set(images.values()) & set(empty)
    if both:
        raise KeyMapError(f"key map: {sorted(both)} both fed and left empty")
    unfed = [f for f in image_features if f not in images.values() and f not in empty]
    if unfed:
        raise KeyMapError(f"key map: image feature(s) {unfed} fed by no wire key; map one to each, or set it to "
                          f'null to leave that camera empty (e.g. {{"{unfed[0]}": null}})')
    if not images:
        raise KeyMapError("key map: every camera is empty; lerobot's pi0.5 needs at least one image")
    if len(states) != 1:
        raise KeyMapError(f"key map: exactly one wire key must feed {STATE_FEATURE} (got {len(states)})")
    return images, tuple(empty), states[0]
