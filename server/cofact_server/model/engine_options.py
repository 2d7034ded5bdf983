"""EngineOptions: how CofactPI05 runs its hot path. Each field is also a cofact-serve flag
(serving/config.py generates the flags from `metadata["help"]` and `metadata.get("choices")`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EngineOptions:
    pass
