"""The contract between the service and what runs the model: the in-process DynamicBatcher and the
Ray Serve deployment both implement `Backend` (backend_start.py starts the one the config names)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cofact_client.metadata import ServerMetadata
from cofact_server.model.params import CofactParams
from cofact_server.serving.schema import InputSpec


@dataclass
class InferResult:
    actions: np.ndarray
    queue_s: float
    compute_s: float
    batch_size: int


@runtime_checkable
class Backend(Protocol):
    @property
    def inflight(self) -> int:
        """Requests accepted and not yet answered."""

    async def submit(self, features: dict[str, Any], params: CofactParams, timeout_s: float | None = None,
                     session: str | None = None) -> InferResult:
        """One request's result, or RequestError (RESOURCE_EXHAUSTED, UNAVAILABLE, DEADLINE_EXCEEDED,
        INTERNAL). `session` keeps a connection's requests on one replica where there are several."""

    async def readiness(self) -> dict[str, Any]:
        """What /readyz adds to "ready": queued requests, and each replica's state where there are replicas."""

    async def replica_metrics(self) -> dict[str, bytes]:
        """Each replica's Prometheus text (empty when the model runs in this process)."""

    def end_session(self, session: str) -> None:
        """The connection behind `session` has closed."""

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Refuse new requests, then wait until every accepted one has its answer."""

    async def close(self) -> None:
        """Release the model worker (and, for Ray, the deployment)."""


@dataclass
class StartedBackend:
    backend: Backend
    spec: InputSpec
    metadata: ServerMetadata
    where: str  # for the start-up line and the model_info metric
