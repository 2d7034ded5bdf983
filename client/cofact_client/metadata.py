"""The server's metadata as one typed document, shared by cofact-serve (which publishes it) and
every client (which reads it instead of guessing at key names).

openpi's websocket server sends its metadata as the first frame; cofact-serve sends this
document's `to_wire()` there, over gRPC (as JSON in `Metadata.json`) and at HTTP `/v1/metadata`.
Fields a newer server adds are kept in `extra`, so an older client still reads the rest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


class MetadataError(ValueError):
    """The server's metadata lacks what a client needs (an older or a foreign server)."""


@dataclass(frozen=True)
class AppliedDefaults:
    """The intervention parameters a request gets for what it leaves out."""

    mode: str
    gamma: float
    beta: float


@dataclass(frozen=True)
class ServerMetadata:
    policy_type: str
    checkpoint: str
    image_keys: tuple[str, ...]  # wire keys of the cameras a request must send, in the checkpoint's order
    state_key: str  # wire key of the proprioceptive state
    prompt_key: str  # wire key of the language instruction
    cofact_key: str  # wire key of the per-request intervention map
    action_dim: int  # dims of each returned action (unnormalised, the robot's units)
    chunk_size: int  # actions per returned chunk
    state_dim: int
    image_resolution: tuple[int, int]
    defaults: AppliedDefaults
    modes: tuple[str, ...]  # guidance modes this server accepts
    image_features: Mapping[str, str] = field(default_factory=dict)  # wire key -> the checkpoint's feature
    empty_images: tuple[str, ...] = ()  # checkpoint cameras no request feeds (padded and masked)
    action_space: str | None = None
    ccr: Mapping[str, Any] = field(default_factory=dict)  # CCR as applied: layers, placement, top_k, eps, solver
    device: str = ""
    dtype: str = ""
    server: str = "cofact-serve"
    trained_on: Mapping[str, Any] | None = None
    max_message_bytes: int = 0  # the largest request this server reads (0: not published)
    parameter_ranges: Mapping[str, Any] = field(default_factory=dict)  # {"gamma": [lo, hi], ...} it checks against
    noise_scale: float = 1.0  # std of the flow-matching noise each chunk starts from (1: pi0.5's own)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        """A msgpack/JSON-ready dict. `observation_keys` (wire key -> feature) is kept for older clients."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        out["image_keys"], out["modes"] = list(self.image_keys), list(self.modes)
        out["empty_images"] = list(self.empty_images)
        out["image_resolution"] = list(self.image_resolution)
        out["image_features"], out["ccr"] = dict(self.image_features), dict(self.ccr)
        out["parameter_ranges"] = {k: list(v) for k, v in self.parameter_ranges.items()}
        out["defaults"] = dataclasses.asdict(self.defaults)
        out["observation_keys"] = {**self.image_features, self.state_key: "observation.state", self.prompt_key: "task"}
        return {**self.extra, **out}

    @classmethod
    def from_wire(cls, doc: Mapping[str, Any]) -> ServerMetadata:
        """Raises MetadataError naming the first missing field."""
        if not isinstance(doc, Mapping):
            raise MetadataError(f"server metadata: expected a map, got {type(doc).__name__}")
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        missing = [name for name in required if name not in doc]
        if missing:
            raise MetadataError(f"server metadata: missing {', '.join(missing)} "
                                "(is this a cofact-serve of this version?)")
        values = {k: v for k, v in doc.items() if k in known}
        d = values["defaults"]
        try:
            values["defaults"] = AppliedDefaults(str(d["mode"]), float(d["gamma"]), float(d["beta"]))
            for name in ("image_keys", "modes", "empty_images", "image_resolution"):
                if name in values:
                    values[name] = tuple(values[name])
            for name in ("action_dim", "chunk_size", "state_dim"):
                values[name] = int(values[name])
            if "noise_scale" in values:
                values["noise_scale"] = float(values["noise_scale"])
        except (KeyError, TypeError, ValueError) as exc:
            raise MetadataError(f"server metadata: malformed field ({exc})") from exc
        extra = {k: v for k, v in doc.items() if k not in known and k != "observation_keys"}
        return cls(**values, extra=extra)
