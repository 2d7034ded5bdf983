"""What every transport shares: auth, request checking, the backend call, replies and metrics.

Transports only translate between their wire format and this service; they never see the backend,
and every refusal is counted here (`counted`), once.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from cofact_client.metadata import ServerMetadata
from cofact_server.model.params import CofactParams
from cofact_server.serving.api_key import KeyHeaderError, key_matches, presented_key
from cofact_server.serving.backend import Backend, StartedBackend
from cofact_server.serving.config import ConnectionLimits, Limits
from cofact_server.serving.metrics import ServerMetrics, merge_expositions
from cofact_server.serving.schema import InputSpec, RequestError, parse_request


class CofactService:
    """Exists before the model does, so /healthz and /readyz answer while it loads; `attach` makes it ready."""

    def __init__(self, defaults: CofactParams, metrics: ServerMetrics, limits: Limits, api_key: str | None = None,
                 connections: ConnectionLimits | None = None, metrics_public: bool = False):
        self.defaults = defaults
        self.metrics = metrics
        self.limits = limits
        self.api_key = api_key or None
        self.connections = connections or ConnectionLimits()
        self.metrics_public = metrics_public  # /metrics names the checkpoint: behind the api key by default
        self._backend: Backend | None = None
        self._spec: InputSpec | None = None
        self._metadata: ServerMetadata | None = None
        self.ready = False
        self.draining = False  # set when SIGTERM's drain starts: not ready from then on
        self.capacity_checks: list[Callable[[], str | None]] = []  # each: why no call can be taken now, or None

    def attach(self, started: StartedBackend) -> None:
        self._backend, self._spec = started.backend, started.spec
        self._metadata = dataclasses.replace(started.metadata, max_message_bytes=self.limits.max_message_bytes)
        self.ready = True
        self.metrics.ready.set(1)

    @property
    def metadata(self) -> ServerMetadata | None:
        return self._metadata

    def metadata_wire(self) -> dict[str, Any]:
        if self._metadata is None:
            raise RequestError("the model is not ready yet", code="UNAVAILABLE")
        return self._metadata.to_wire()

    @contextmanager
    def counted(self, transport: str) -> Iterator[None]:
        """Count a RequestError raised inside (a refused request) under its code, and let it through."""
        try:
            yield
        except RequestError as exc:
            self.metrics.request_failure.labels(transport, exc.code).inc()
            raise

    def check_access(self, headers: Iterable[tuple[str | bytes, str | bytes]], transport: str) -> None:
        """With an api key set, the request's headers must present it (`api_key.presented_key`: one rule on
        every transport); else RequestError UNAUTHENTICATED (counted)."""
        if self.api_key is None:
            return
        try:
            presented = presented_key(headers)
        except KeyHeaderError as exc:
            with self.counted(transport):
                raise RequestError(str(exc), code="UNAUTHENTICATED") from None
        if not key_matches(presented, self.api_key):
            with self.counted(transport):
                raise RequestError("missing or wrong api key", code="UNAUTHENTICATED")

    @property
    def max_frame_items(self) -> int:
        """The list items and map entries a websocket frame may hold (codec.unpackb's max_items)."""
        return self._spec.max_wire_items if self._spec is not None else 4096

    def accepts(self, headers: Iterable[tuple[str | bytes, str | bytes]]) -> bool:
        """Whether these headers present the key (always, without one): a connection guard's question, not counted."""
        if self.api_key is None:
            return True
        try:
            return key_matches(presented_key(headers), self.api_key)
        except KeyHeaderError:
            return False

    def check_size(self, n_bytes: int) -> None:
        if n_bytes > self.limits.max_message_bytes:
            raise RequestError(f"message of {n_bytes} bytes exceeds the limit of {self.limits.max_message_bytes} bytes",
                               code="RESOURCE_EXHAUSTED")

    async def infer(self, observation: Any, transport: str, session: str | None = None) -> dict[str, Any]:
        """Serve one request: its reply, or a RequestError (counted)."""
        start = time.perf_counter()
        with self.counted(transport):
            if not self.ready or self._backend is None:
                raise RequestError("the model is not ready yet", code="UNAVAILABLE")
            features, params = parse_request(self._spec, observation, self.defaults)
            result = await self._backend.submit(features, params, self.limits.request_timeout_s, session=session)
        total = time.perf_counter() - start
        self.metrics.request_success.labels(transport).inc()
        self.metrics.request_duration.labels(transport).observe(total)
        return {
            "actions": result.actions,
            "server_timing": {"infer_ms": result.compute_s * 1e3, "queue_ms": result.queue_s * 1e3,
                              "total_ms": total * 1e3, "batch_size": result.batch_size},
            "cofact": {"mode": params.mode, "gamma": params.gamma, "beta": params.beta, "seed": params.seed,
                       **({"rtc": params.rtc.describe()} if params.rtc is not None else {})},
        }

    def end_session(self, session: str) -> None:
        if self._backend is not None:
            self._backend.end_session(session)

    async def readiness(self) -> dict[str, Any] | None:
        """/readyz's body when ready, else None; {"status": "busy" | "draining", "reason": ...} when a transport has
        no slot left for a new call or SIGTERM's drain has begun."""
        if self.draining:
            return {"status": "draining", "reason": f"shutting down: finishing {self.inflight} in flight"}
        if not self.ready or self._backend is None:
            return None
        if full := [why for check in self.capacity_checks if (why := check())]:
            return {"status": "busy", "reason": "; ".join(full)}
        body = await self._backend.readiness()
        if not body.get("replicas"):
            body.pop("replicas", None)
        return {"status": "ready", **body}

    @property
    def inflight(self) -> int:
        return self._backend.inflight if self._backend is not None else 0

    async def drain(self, timeout_s: float) -> None:
        """Not ready (/readyz 503) from now; no new requests; those accepted get their answers (within timeout_s)."""
        self.draining = True
        self.metrics.ready.set(0)
        if self._backend is not None:
            await self._backend.drain(timeout_s)
        self.ready = False
        self.metrics.ready.set(0)

    async def close(self) -> None:
        if self._backend is not None:
            await self._backend.close()

    async def metrics_text(self) -> bytes:
        """This process's metrics plus, on a multi-replica backend, each replica's."""
        front = self.metrics.render()
        replicas = await self._backend.replica_metrics() if self._backend is not None else {}
        if not replicas:
            return front
        return merge_expositions(front, replicas)
